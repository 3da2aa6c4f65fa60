//! The sidecar's JSON-lines protocol over loopback TCP: one request object per
//! line, one reply per line, `hello` first. See `sidecar/arx5_sidecar.py`.
use std::io::{BufReader, ErrorKind, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::Duration;

use serde::Deserialize;
use serde_json::{json, Map, Value};
use vadf_api::lines::{read_line_limited, Deadline, LineError};
use vadf_api::text::excerpt;

use crate::error::bad_reply;
use crate::Arx5Error;

/// Protocol version this client speaks; the sidecar must speak the same.
/// 2: `hello` carries the session token; `stop` needs the control role;
/// `get_state` and `heartbeat` report the watchdog's heartbeat.
pub const PROTOCOL_VERSION: u32 = 2;

/// The sidecar's watchdog deadline is at most this, ms.
pub const MAX_WATCHDOG_MS: f64 = 200.0;

/// More joints than any arm the SDK knows: a larger `joint_dof` is a bad reply.
pub(crate) const MAX_DOF: usize = 16;

/// The longest reply line accepted (the largest, `hello`, is a few KiB).
pub const MAX_REPLY_BYTES: usize = 1 << 20;

/// Joint limits and rates from the SDK's robot configuration, as the sidecar reports them.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Limits {
    /// Lower joint position limit, rad.
    pub joint_pos_min: Vec<f64>,
    /// Upper joint position limit, rad.
    pub joint_pos_max: Vec<f64>,
    /// Joint speed limit, rad/s.
    pub joint_vel_max: Vec<f64>,
    /// Joint torque limit, N·m.
    pub joint_torque_max: Vec<f64>,
    /// End-effector speed limit (xyz m/s, rpy rad/s).
    pub ee_vel_max: Vec<f64>,
    /// Gripper opening at full open, m.
    pub gripper_width: f64,
    /// Gripper speed limit, m/s.
    pub gripper_vel_max: f64,
}

/// The sidecar's answer to `hello`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Hello {
    /// Protocol version.
    pub protocol: u32,
    /// Sidecar program version.
    pub sidecar: String,
    /// SDK name and version (`arx5-interface 0.1.5`).
    pub sdk: String,
    /// `sim` or `hardware`.
    pub backend: String,
    /// Robot model (`X5`, `L5`...).
    pub robot_model: String,
    /// CAN interface the sidecar holds the lock of.
    pub can_interface: String,
    /// Joints (6 for X5/L5).
    pub joint_dof: usize,
    /// SDK controller period, s (0.002).
    pub controller_dt: f64,
    /// Watchdog deadline, ms.
    pub watchdog_ms: f64,
    /// The sidecar's per-command joint jump cap, rad.
    pub max_joint_step: f64,
    /// The sidecar's per-command gripper jump cap, m.
    pub max_gripper_step: f64,
    /// The sidecar's per-command end-effector translation cap, m.
    pub max_eef_step_m: f64,
    /// The sidecar's per-command end-effector rotation cap, rad.
    pub max_eef_step_rad: f64,
    /// Home joint position, rad.
    pub home_joint_pos: Vec<f64>,
    /// End-effector pose at home (xyz, rpy).
    pub home_pose: Vec<f64>,
    /// SDK limits.
    pub limits: Limits,
    /// Role granted on this connection.
    pub role: String,
}

/// One `get_state` reply.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ArmState {
    /// `position`, `damping` or `emergency`.
    pub mode: String,
    /// Why the arm is in this mode.
    pub reason: String,
    /// Joint positions, rad.
    pub joint_pos: Vec<f64>,
    /// Joint velocities, rad/s.
    pub joint_vel: Vec<f64>,
    /// Joint torques, N·m.
    pub joint_torque: Vec<f64>,
    /// Gripper opening, m.
    pub gripper_pos: f64,
    /// Gripper speed, m/s.
    pub gripper_vel: f64,
    /// End-effector pose (xyz m, rpy rad) by forward kinematics.
    pub eef_pose: Vec<f64>,
    /// The joint target being tracked, if any.
    pub target: Option<Vec<f64>>,
    /// Time since the controlling client's last command, ms.
    pub last_cmd_age_ms: f64,
    /// Time since the sidecar's watchdog last finished a check, ms: older
    /// than the watchdog deadline means nothing would damp a silent client.
    pub watchdog_age_ms: f64,
    /// How many times the watchdog fired.
    pub watchdog_fired: u64,
    /// Silence the watchdog measured when it last fired, ms.
    pub last_watchdog_silence_ms: Option<f64>,
    /// Commands that were clipped.
    pub clip_count: u64,
}

/// Role of a connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// May command the arm; one at a time.
    Control,
    /// Read-only.
    Observer,
}

/// A connection to the sidecar. After a transport failure it stays broken:
/// every later request fails at once (no silent retry).
pub struct Conn {
    addr: String,
    writer: TcpStream,
    reader: BufReader<TcpStream>,
    timeout: Duration,
    next_id: u64,
    broken: Option<String>,
    /// Joints of the arm, from `hello`: every state is checked against it.
    dof: Option<usize>,
}

impl Conn {
    /// Connects with `timeout` for connecting and for every reply (the
    /// whole reply: a sidecar that trickles bytes does not stretch it).
    pub fn connect(addr: &str, timeout: Duration) -> Result<Conn, Arx5Error> {
        let err = |source| Arx5Error::Connect {
            addr: addr.to_string(),
            source,
        };
        let sock = addr
            .to_socket_addrs()
            .map_err(err)?
            .next()
            .ok_or_else(|| err(std::io::Error::new(ErrorKind::InvalidInput, "no address")))?;
        let stream = TcpStream::connect_timeout(&sock, timeout).map_err(err)?;
        stream.set_nodelay(true).map_err(err)?;
        stream.set_read_timeout(Some(timeout)).map_err(err)?;
        stream.set_write_timeout(Some(timeout)).map_err(err)?;
        let reader = BufReader::new(stream.try_clone().map_err(err)?);
        Ok(Conn {
            addr: addr.to_string(),
            writer: stream,
            reader,
            timeout,
            next_id: 1,
            broken: None,
            dof: None,
        })
    }

    /// The sidecar's address.
    pub fn addr(&self) -> &str {
        &self.addr
    }

    /// Changes the reply timeout (reset takes longer than a command).
    pub fn set_timeout(&mut self, timeout: Duration) -> Result<(), Arx5Error> {
        if timeout.is_zero() {
            return Err(self.lost("set_timeout", "a zero timeout".into()));
        }
        self.timeout = timeout;
        Ok(())
    }

    /// One reply line: at most [`MAX_REPLY_BYTES`], complete within the
    /// reply timeout; `None` when the sidecar closed the connection.
    fn read_reply(&mut self) -> Result<Option<Vec<u8>>, LineError> {
        // The writer is the same socket: its timeout is the reader's.
        let socket = &self.writer;
        let mut set = |left: Duration| socket.set_read_timeout(Some(left));
        let deadline = Deadline::after(self.timeout, &mut set);
        read_line_limited(&mut self.reader, MAX_REPLY_BYTES, Some(deadline))
    }

    fn lost(&self, op: &str, detail: String) -> Arx5Error {
        Arx5Error::Lost {
            addr: self.addr.clone(),
            op: op.to_string(),
            detail,
        }
    }

    /// Sends one request and returns the reply's fields, or the sidecar's
    /// refusal as an error (`damping` and `emergency` get their own variants).
    pub fn request(&mut self, op: &str, fields: Value) -> Result<Value, Arx5Error> {
        if let Some(why) = &self.broken {
            return Err(self.lost(op, format!("connection already failed earlier: {why}")));
        }
        let r = self.exchange(op, fields);
        if let Err(Arx5Error::Lost { detail, .. }) = &r {
            self.broken = Some(detail.clone());
        }
        r
    }

    fn exchange(&mut self, op: &str, fields: Value) -> Result<Value, Arx5Error> {
        let id = self.next_id;
        self.next_id += 1;
        let mut msg = match fields {
            Value::Object(m) => m,
            Value::Null => Map::new(),
            other => {
                return Err(Arx5Error::BadReply {
                    op: op.into(),
                    detail: format!("request fields must be an object, found {other}"),
                })
            }
        };
        msg.insert("op".into(), json!(op));
        msg.insert("id".into(), json!(id));
        let mut line = serde_json::to_string(&Value::Object(msg)).expect("json values serialise");
        line.push('\n');
        if let Err(e) = self.writer.write_all(line.as_bytes()) {
            return Err(self.lost(op, format!("write failed: {e}")));
        }
        let reply = match self.read_reply() {
            Ok(Some(line)) => line,
            Ok(None) => return Err(self.lost(op, "the sidecar closed the connection".into())),
            Err(e) => return Err(self.lost(op, e.to_string())),
        };
        let v: Value = serde_json::from_slice(&reply).map_err(|e| Arx5Error::BadReply {
            op: op.into(),
            detail: format!(
                "not JSON ({e}): {}",
                excerpt(String::from_utf8_lossy(&reply).trim())
            ),
        })?;
        if v.get("id").and_then(Value::as_u64) != Some(id) {
            self.broken = Some("reply id out of sequence".into());
            return Err(self.lost(
                op,
                format!("reply id {:?} does not match request id {id}", v.get("id")),
            ));
        }
        if v.get("ok").and_then(Value::as_bool) == Some(true) {
            return Ok(v);
        }
        let code = v
            .pointer("/error/code")
            .and_then(Value::as_str)
            .unwrap_or("unknown")
            .to_string();
        let message = v
            .pointer("/error/message")
            .and_then(Value::as_str)
            .unwrap_or("(no message)")
            .to_string();
        Err(match code.as_str() {
            "damping" => Arx5Error::Damping { reason: message },
            "emergency" => Arx5Error::Emergency { reason: message },
            "protocol_mismatch" => Arx5Error::VersionMismatch {
                addr: self.addr.clone(),
                client: PROTOCOL_VERSION,
                sidecar: message,
                crate_version: env!("CARGO_PKG_VERSION"),
            },
            _ => Arx5Error::Refused {
                op: op.into(),
                code,
                message,
            },
        })
    }

    /// The `hello` exchange with the sidecar's session `token`; checks the
    /// protocol version, every field and the granted role.
    pub fn hello(&mut self, role: Role, token: &str) -> Result<Hello, Arx5Error> {
        let role = match role {
            Role::Control => "control",
            Role::Observer => "observer",
        };
        let v = self.request(
            "hello",
            json!({
                "protocol": PROTOCOL_VERSION,
                "token": token,
                "role": role,
                "client": format!("vadf-arx5 {}", env!("CARGO_PKG_VERSION")),
            }),
        )?;
        let h = check_hello(&self.addr, v)?;
        if h.role != role {
            return Err(Arx5Error::BadReply {
                op: "hello".into(),
                detail: format!("asked for role {role}, granted {:?}", h.role),
            });
        }
        self.dof = Some(h.joint_dof);
        Ok(h)
    }

    /// Ends the connection and waits (up to the reply timeout) until the
    /// sidecar has closed its side, so the control role is released when
    /// this returns.
    pub fn close(&mut self) {
        self.broken = Some("connection closed by this client".into());
        if self.writer.shutdown(std::net::Shutdown::Write).is_err() {
            return;
        }
        let until = std::time::Instant::now() + self.timeout;
        while std::time::Instant::now() < until {
            if !matches!(self.read_reply(), Ok(Some(_))) {
                return;
            }
        }
    }

    /// `get_state`, checked against the arm of `hello`.
    pub fn state(&mut self) -> Result<ArmState, Arx5Error> {
        let v = self.request("get_state", Value::Null)?;
        self.parse_state("get_state", v)
    }

    /// A state reply (`get_state`, `reset_to_home`), every field checked.
    pub fn parse_state(&self, op: &str, v: Value) -> Result<ArmState, Arx5Error> {
        let dof = self.dof.ok_or_else(|| Arx5Error::BadReply {
            op: op.into(),
            detail: "a state before `hello`".into(),
        })?;
        check_state(op, v, dof)
    }
}

/// A state reply of an arm with `dof` joints, every field checked.
pub fn check_state(op: &str, v: Value, dof: usize) -> Result<ArmState, Arx5Error> {
    let s: ArmState = parse(op, v)?;
    bad_reply(op, s.check(dof))?;
    Ok(s)
}

/// Parses a reply into `T`, naming the request on failure.
pub fn parse<T: serde::de::DeserializeOwned>(op: &str, v: Value) -> Result<T, Arx5Error> {
    serde_json::from_value(v).map_err(|e| Arx5Error::BadReply {
        op: op.into(),
        detail: e.to_string(),
    })
}

/// Checks a `hello` reply: the protocol must be [`PROTOCOL_VERSION`] and the
/// description complete and consistent.
pub fn check_hello(addr: &str, v: Value) -> Result<Hello, Arx5Error> {
    let proto = v.get("protocol").and_then(Value::as_u64);
    if proto != Some(PROTOCOL_VERSION as u64) {
        let sidecar = v
            .get("sidecar")
            .and_then(Value::as_str)
            .unwrap_or("unknown version");
        return Err(Arx5Error::VersionMismatch {
            addr: addr.into(),
            client: PROTOCOL_VERSION,
            sidecar: match proto {
                Some(p) => format!("protocol {p} (sidecar {sidecar})"),
                None => format!("no protocol version (sidecar {sidecar})"),
            },
            crate_version: env!("CARGO_PKG_VERSION"),
        });
    }
    let h: Hello = parse("hello", v)?;
    bad_reply("hello", h.check())?;
    Ok(h)
}
