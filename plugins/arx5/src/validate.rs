//! Checks of every number the sidecar reports (`hello`, `get_state`,
//! command replies): lengths, finiteness and ranges. A reply that fails is a
//! [`crate::Arx5Error::BadReply`] naming the field; nothing in it is used.
use crate::protocol::{ArmState, Hello, Limits, MAX_DOF, MAX_WATCHDOG_MS};

/// What is wrong with one field.
type Check = Result<(), String>;

fn finite(key: &str, x: f64) -> Check {
    if x.is_finite() {
        Ok(())
    } else {
        Err(format!("`{key}` is {x}"))
    }
}

fn positive(key: &str, x: f64) -> Check {
    finite(key, x)?;
    if x > 0.0 {
        Ok(())
    } else {
        Err(format!("`{key}` = {x} must be positive"))
    }
}

fn non_negative(key: &str, x: f64) -> Check {
    finite(key, x)?;
    if x >= 0.0 {
        Ok(())
    } else {
        Err(format!("`{key}` = {x} must not be negative"))
    }
}

/// `n` finite values.
pub(crate) fn vector(key: &str, v: &[f64], n: usize) -> Check {
    if v.len() != n {
        return Err(format!("`{key}`: expected {n} values, found {}", v.len()));
    }
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(format!("`{key}[{i}]` is {}", v[i])),
        None => Ok(()),
    }
}

/// `n` positive values.
fn positive_vector(key: &str, v: &[f64], n: usize) -> Check {
    vector(key, v, n)?;
    match v.iter().position(|&x| x <= 0.0) {
        Some(i) => Err(format!("`{key}[{i}]` = {} must be positive", v[i])),
        None => Ok(()),
    }
}

impl Limits {
    /// Every limit of a `dof`-joint arm present, finite, ordered.
    pub fn check(&self, dof: usize) -> Result<(), String> {
        vector("limits.joint_pos_min", &self.joint_pos_min, dof)?;
        vector("limits.joint_pos_max", &self.joint_pos_max, dof)?;
        if let Some(i) = (0..dof).find(|&i| self.joint_pos_min[i] >= self.joint_pos_max[i]) {
            return Err(format!(
                "`limits.joint_pos_min[{i}]` = {} is not below `limits.joint_pos_max[{i}]` = {}",
                self.joint_pos_min[i], self.joint_pos_max[i]
            ));
        }
        positive_vector("limits.joint_vel_max", &self.joint_vel_max, dof)?;
        positive_vector("limits.joint_torque_max", &self.joint_torque_max, dof)?;
        positive_vector("limits.ee_vel_max", &self.ee_vel_max, 6)?;
        positive("limits.gripper_width", self.gripper_width)?;
        positive("limits.gripper_vel_max", self.gripper_vel_max)
    }
}

impl Hello {
    /// Every field in range: `joint_dof`, the watchdog deadline (0, 200] ms,
    /// positive step caps and controller period, vectors of the right length.
    pub fn check(&self) -> Result<(), String> {
        let d = self.joint_dof;
        if !(1..=MAX_DOF).contains(&d) {
            return Err(format!("`joint_dof` = {d} is outside 1 ..= {MAX_DOF}"));
        }
        if self.backend != "sim" && self.backend != "hardware" {
            return Err(format!(
                "`backend` = {:?}; expected sim or hardware",
                self.backend
            ));
        }
        positive("controller_dt", self.controller_dt)?;
        positive("watchdog_ms", self.watchdog_ms)?;
        if self.watchdog_ms > MAX_WATCHDOG_MS {
            return Err(format!(
                "`watchdog_ms` = {} is above {MAX_WATCHDOG_MS}",
                self.watchdog_ms
            ));
        }
        for (k, x) in [
            ("max_joint_step", self.max_joint_step),
            ("max_gripper_step", self.max_gripper_step),
            ("max_eef_step_m", self.max_eef_step_m),
            ("max_eef_step_rad", self.max_eef_step_rad),
        ] {
            positive(k, x)?;
        }
        vector("home_joint_pos", &self.home_joint_pos, d)?;
        vector("home_pose", &self.home_pose, 6)?;
        self.limits.check(d)
    }
}

impl ArmState {
    /// Every field of the state of a `dof`-joint arm present and finite.
    pub fn check(&self, dof: usize) -> Result<(), String> {
        if !matches!(self.mode.as_str(), "position" | "damping" | "emergency") {
            return Err(format!(
                "`mode` = {:?}; expected position, damping or emergency",
                self.mode
            ));
        }
        vector("joint_pos", &self.joint_pos, dof)?;
        vector("joint_vel", &self.joint_vel, dof)?;
        vector("joint_torque", &self.joint_torque, dof)?;
        vector("eef_pose", &self.eef_pose, 6)?;
        if let Some(t) = &self.target {
            vector("target", t, dof)?;
        }
        finite("gripper_pos", self.gripper_pos)?;
        finite("gripper_vel", self.gripper_vel)?;
        non_negative("last_cmd_age_ms", self.last_cmd_age_ms)?;
        non_negative("watchdog_age_ms", self.watchdog_age_ms)?;
        if let Some(s) = self.last_watchdog_silence_ms {
            non_negative("last_watchdog_silence_ms", s)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::bad_reply;

    fn limits() -> Limits {
        Limits {
            joint_pos_min: vec![-1.0; 2],
            joint_pos_max: vec![1.0; 2],
            joint_vel_max: vec![5.0; 2],
            joint_torque_max: vec![30.0; 2],
            ee_vel_max: vec![1.0; 6],
            gripper_width: 0.088,
            gripper_vel_max: 0.3,
        }
    }

    fn state() -> ArmState {
        ArmState {
            mode: "position".into(),
            reason: "reset_to_home".into(),
            joint_pos: vec![0.0; 2],
            joint_vel: vec![0.0; 2],
            joint_torque: vec![0.0; 2],
            gripper_pos: 0.0,
            gripper_vel: 0.0,
            eef_pose: vec![0.0; 6],
            target: Some(vec![0.0; 2]),
            last_cmd_age_ms: 3.0,
            watchdog_age_ms: 1.0,
            watchdog_fired: 0,
            last_watchdog_silence_ms: None,
            clip_count: 0,
        }
    }

    #[test]
    fn limits_need_lengths_order_and_finite_values() {
        limits().check(2).unwrap();
        let mut l = limits();
        l.joint_vel_max.pop();
        let e = l.check(2).unwrap_err();
        assert!(
            e.contains("joint_vel_max`: expected 2 values, found 1"),
            "{e}"
        );
        let mut l = limits();
        l.joint_pos_max[1] = f64::NAN;
        assert!(l.check(2).unwrap_err().contains("joint_pos_max[1]` is NaN"));
        let mut l = limits();
        l.joint_pos_min[0] = 2.0;
        assert!(l.check(2).unwrap_err().contains("is not below"));
        let mut l = limits();
        l.gripper_width = -0.1;
        assert!(l.check(2).unwrap_err().contains("must be positive"));
    }

    #[test]
    fn states_need_every_field_finite_and_complete() {
        state().check(2).unwrap();
        let cases: [(fn(&mut ArmState), &str); 7] = [
            (
                |s| s.joint_pos.truncate(1),
                "`joint_pos`: expected 2 values, found 1",
            ),
            (|s| s.joint_vel[0] = f64::NAN, "`joint_vel[0]` is NaN"),
            (
                |s| s.eef_pose.push(0.0),
                "`eef_pose`: expected 6 values, found 7",
            ),
            (|s| s.gripper_pos = f64::INFINITY, "`gripper_pos` is inf"),
            (|s| s.target = Some(vec![0.0]), "`target`: expected 2"),
            (
                |s| s.watchdog_age_ms = -1.0,
                "`watchdog_age_ms` = -1 must not be negative",
            ),
            (
                |s| s.mode = "flying".into(),
                "expected position, damping or emergency",
            ),
        ];
        for (spoil, msg) in cases {
            let mut s = state();
            spoil(&mut s);
            let e = s.check(2).unwrap_err();
            assert!(e.contains(msg), "{msg}: {e}");
        }
    }

    fn hello() -> Hello {
        Hello {
            protocol: crate::protocol::PROTOCOL_VERSION,
            sidecar: "0.2.0".into(),
            sdk: "arx5-interface 0.1.5".into(),
            backend: "sim".into(),
            robot_model: "X5".into(),
            can_interface: "can0".into(),
            joint_dof: 2,
            controller_dt: 0.002,
            watchdog_ms: 200.0,
            max_joint_step: 0.2,
            max_gripper_step: 0.02,
            max_eef_step_m: 0.03,
            max_eef_step_rad: 0.15,
            home_joint_pos: vec![0.0; 2],
            home_pose: vec![0.0; 6],
            limits: limits(),
            role: "control".into(),
        }
    }

    #[test]
    fn hellos_need_every_field_in_range() {
        hello().check().unwrap();
        let cases: [(fn(&mut Hello), &str); 8] = [
            (
                |h| h.watchdog_ms = -5.0,
                "`watchdog_ms` = -5 must be positive",
            ),
            (
                |h| h.watchdog_ms = 500.0,
                "`watchdog_ms` = 500 is above 200",
            ),
            (|h| h.watchdog_ms = f64::NAN, "`watchdog_ms` is NaN"),
            (|h| h.joint_dof = 0, "`joint_dof` = 0 is outside"),
            (
                |h| h.home_pose.truncate(3),
                "`home_pose`: expected 6 values, found 3",
            ),
            (
                |h| h.home_joint_pos[1] = f64::NAN,
                "`home_joint_pos[1]` is NaN",
            ),
            (
                |h| h.max_joint_step = 0.0,
                "`max_joint_step` = 0 must be positive",
            ),
            (
                |h| h.limits.ee_vel_max.clear(),
                "`limits.ee_vel_max`: expected 6",
            ),
        ];
        for (spoil, msg) in cases {
            let mut h = hello();
            spoil(&mut h);
            let e = h.check().unwrap_err();
            assert!(e.contains(msg), "{msg}: {e}");
        }
    }

    #[test]
    fn a_failed_check_is_a_bad_reply_naming_the_op() {
        let e = bad_reply("get_state", Err("`x` is NaN".into()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("`get_state`") && e.contains("`x` is NaN"), "{e}");
    }
}
