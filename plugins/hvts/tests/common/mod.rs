//! Synthetic pick-place demonstrations with known stages, for tests until
//! the sim's `pick-place` lands: reach (fast, open), grasp (slow descent,
//! close), transport (fast, curved detour on one of two routes, closed),
//! place (slow descent, open) and retract (fast, open).
#![allow(dead_code)]
use rand::Rng as _;
use vadf_api::rng::seeded;
use vadf_api::DemoTrace;

/// Ground-truth stage names in order.
pub const STAGES: [&str; 5] = ["reach", "grasp", "transport", "place", "retract"];

fn min_jerk(t: f32) -> f32 {
    let t = t.clamp(0.0, 1.0);
    10.0 * t.powi(3) - 15.0 * t.powi(4) + 6.0 * t.powi(5)
}

/// One demo: states `[x, y, z, gripper]`, actions = next position + gripper
/// command, and the true stage of every step.
pub fn demo(seed: u64) -> (DemoTrace, Vec<usize>) {
    let mut rng = seeded(seed);
    let mut u = |a: f32, b: f32| rng.random_range(a..b);
    let start = [u(-0.3, 0.3), u(-0.3, 0.3), u(0.25, 0.35)];
    let obj = [u(-0.2, 0.2), u(0.2, 0.4), 0.02];
    let goal = [u(-0.2, 0.2), u(-0.4, -0.2), 0.04];
    let route = if u(0.0, 1.0) < 0.5 { 1.0 } else { -1.0 };
    let n_reach = u(28.0, 40.0) as usize;
    let n_desc = u(14.0, 20.0) as usize;
    let n_close = 4;
    let n_trans = u(40.0, 55.0) as usize;
    let n_place = u(14.0, 20.0) as usize;
    let n_open = 4;
    let n_ret = u(18.0, 26.0) as usize;
    let noise = 0.0008;
    let mut states: Vec<Vec<f32>> = Vec::new();
    let mut labels = Vec::new();
    let mut push = |p: [f32; 3], g: f32, stage: usize, rng: &mut vadf_api::rng::Rng| {
        states.push(vec![
            p[0] + rng.random_range(-noise..noise),
            p[1] + rng.random_range(-noise..noise),
            p[2] + rng.random_range(-noise..noise),
            g,
        ]);
        labels.push(stage);
    };
    let mut rng = seeded(seed ^ 0xabcdef);
    let above = [obj[0], obj[1], 0.10];
    let lerp = |a: [f32; 3], b: [f32; 3], s: f32| {
        [
            a[0] + (b[0] - a[0]) * s,
            a[1] + (b[1] - a[1]) * s,
            a[2] + (b[2] - a[2]) * s,
        ]
    };
    for i in 0..n_reach {
        push(
            lerp(start, above, min_jerk(i as f32 / (n_reach - 1) as f32)),
            1.0,
            0,
            &mut rng,
        );
    }
    let grasp_at = [obj[0], obj[1], obj[2] + 0.01];
    for i in 0..n_desc {
        push(
            lerp(above, grasp_at, (i + 1) as f32 / n_desc as f32),
            1.0,
            1,
            &mut rng,
        );
    }
    for i in 0..n_close {
        push(grasp_at, 1.0 - (i + 1) as f32 / n_close as f32, 1, &mut rng);
    }
    let above_goal = [goal[0], goal[1], 0.12];
    let lift = [obj[0], obj[1], 0.15];
    for i in 0..n_trans {
        let s = min_jerk(i as f32 / (n_trans - 1) as f32);
        let mut p = lerp(lift, above_goal, s);
        // Detour around the obstacle on one of two routes.
        p[0] += route * 0.25 * (std::f32::consts::PI * s).sin();
        // Lift at the start.
        p[2] += (grasp_at[2] - lift[2]) * (1.0 - (s * 6.0).min(1.0));
        push(p, 0.0, 2, &mut rng);
    }
    let place_at = [goal[0], goal[1], goal[2] + 0.01];
    for i in 0..n_place {
        push(
            lerp(above_goal, place_at, (i + 1) as f32 / n_place as f32),
            0.0,
            3,
            &mut rng,
        );
    }
    for i in 0..n_open {
        push(place_at, (i + 1) as f32 / n_open as f32, 3, &mut rng);
    }
    let away = [goal[0] * 0.5, goal[1] * 0.5, 0.3];
    for i in 0..n_ret {
        push(
            lerp(place_at, away, min_jerk((i + 1) as f32 / n_ret as f32)),
            1.0,
            4,
            &mut rng,
        );
    }
    let actions = states
        .iter()
        .enumerate()
        .map(|(i, _)| states[(i + 1).min(states.len() - 1)].clone())
        .collect();
    (
        DemoTrace {
            frames: vec![],
            states,
            actions,
        },
        labels,
    )
}

/// Fraction of equal entries.
pub fn accuracy(a: &[usize], b: &[usize]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).filter(|(x, y)| x == y).count() as f64 / a.len() as f64
}
