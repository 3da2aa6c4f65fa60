//! Task-level behaviour: experts solve, random policies do not, demos are
//! deterministic and (for pick-place) bimodal, stages and tolerances hold.
use vadf_sim::{
    expert_episode, generate_demos, pick_place, push, random_episode, DemoOptions, SimConfig,
    SimEnv, TaskKind,
};

fn env(task: TaskKind) -> SimEnv {
    SimEnv::new(SimConfig::new(task), 0).unwrap()
}

fn rates(task: TaskKind) -> (usize, usize) {
    let mut e = env(task);
    let mut expert = 0;
    let mut random = 0;
    for seed in 0..100 {
        expert += expert_episode(&mut e, seed, false).unwrap().success as usize;
        random += random_episode(&mut e, seed).unwrap().success as usize;
    }
    (expert, random)
}

#[test]
fn pick_place_expert_solves_random_does_not() {
    let (expert, random) = rates(TaskKind::PickPlace);
    assert!(expert >= 95, "expert solved {expert}/100");
    assert!(random <= 5, "random policy solved {random}/100");
}

#[test]
fn push_expert_solves_random_does_not() {
    let (expert, random) = rates(TaskKind::Push);
    assert!(expert >= 95, "expert solved {expert}/100");
    assert!(random <= 5, "random policy solved {random}/100");
}

#[test]
fn demos_are_deterministic_by_seed() {
    for task in TaskKind::ALL {
        let a = generate_demos(&DemoOptions::new(task, 3, 11)).unwrap();
        let b = generate_demos(&DemoOptions::new(task, 3, 11)).unwrap();
        let c = generate_demos(&DemoOptions::new(task, 3, 12)).unwrap();
        assert_eq!(a, b);
        assert_ne!(a.buffer.state, c.buffer.state);
        a.buffer.validate().unwrap();
        assert_eq!(a.buffer.n_episodes(), 3);
        assert_eq!(a.seeds, vec![11, 12, 13]);
        assert_eq!(a.stages.len(), a.buffer.len());
        // Every action of a demo lies within the limits.
        let (lo, hi) = task.action_limits();
        for t in 0..a.buffer.len() {
            for (j, v) in a.buffer.action_row(t).iter().enumerate() {
                assert!(*v >= lo[j] && *v <= hi[j], "step {t} dim {j}: {v}");
            }
        }
    }
}

/// The side of the wall the object passes: its x when it crosses y = 0.5 held.
fn route_left(states: &[Vec<f32>]) -> Option<bool> {
    states
        .iter()
        .find(|s| s[3] > 0.5 && s[5] > 0.5)
        .map(|s| s[4] < 0.5)
}

#[test]
fn pick_place_demos_take_both_routes() {
    let d = generate_demos(&DemoOptions::new(TaskKind::PickPlace, 60, 0)).unwrap();
    let mut left = 0;
    for e in 0..d.buffer.n_episodes() {
        let states: Vec<Vec<f32>> = d
            .buffer
            .episode_range(e)
            .map(|t| d.buffer.state_row(t).to_vec())
            .collect();
        left += route_left(&states).expect("object carried past the wall") as usize;
    }
    assert!((15..=45).contains(&left), "{left}/60 demos went left");
}

fn assert_stages_in_order(task: TaskKind) {
    let mut e = env(task);
    let n = task.stage_names().len();
    for seed in 0..20 {
        let ep = expert_episode(&mut e, seed, false).unwrap();
        assert!(ep.success);
        let mut seen = vec![false; n];
        for w in ep.stages.windows(2) {
            assert!(
                w[1] >= w[0],
                "seed {seed}: stage went back {} -> {}",
                w[0],
                w[1]
            );
        }
        for s in &ep.stages {
            seen[*s] = true;
        }
        // Reach/approach first; every stage visited except possibly a
        // zero-length one in push (the push may land in align directly).
        assert_eq!(ep.stages[0], 0);
        assert_eq!(*ep.stages.last().unwrap(), n - 1);
        let visited = seen.iter().filter(|v| **v).count();
        assert!(
            visited >= n - 1 + (task == TaskKind::PickPlace) as usize,
            "seed {seed}: {seen:?}"
        );
        for r in &ep.rewards {
            assert!((0.0..=1.0).contains(r));
        }
        assert_eq!(*ep.rewards.last().unwrap(), 1.0);
    }
}

#[test]
fn expert_stages_advance_in_task_order() {
    assert_stages_in_order(TaskKind::PickPlace);
    assert_stages_in_order(TaskKind::Push);
}

/// Drives the pick-place gripper to `target` (open) and closes it there.
fn close_at(e: &mut SimEnv, target: (f32, f32)) -> Vec<f32> {
    for _ in 0..40 {
        e.step(&[target.0, target.1, 0.0]).unwrap();
    }
    for _ in 0..5 {
        e.step(&[target.0, target.1, 1.0]).unwrap();
    }
    e.state()
}

#[test]
fn grasp_needs_the_gripper_within_tolerance() {
    let mut e = env(TaskKind::PickPlace);
    let s = e.state();
    let (ox, oy) = (s[4], s[5]);
    let miss = close_at(&mut e, (ox + pick_place::GRASP_TOL + 0.01, oy));
    assert_eq!(miss[2], 1.0, "closed");
    assert_eq!(miss[3], 0.0, "closing 0.03 away must not grasp");
    // Closed gripper moved onto the object: still no grasp until it reopens and closes.
    for _ in 0..30 {
        e.step(&[ox, oy, 1.0]).unwrap();
    }
    assert_eq!(e.state()[3], 0.0);
    let hit = close_at(&mut e, (ox + 0.01, oy));
    assert_eq!(hit[3], 1.0, "closing 0.01 away grasps");
    // The object follows the gripper.
    for _ in 0..30 {
        e.step(&[ox + 0.01, oy + 0.1, 1.0]).unwrap();
    }
    let s = e.state();
    assert!((s[5] - (oy + 0.1)).abs() < 0.01, "object y {}", s[5]);
    assert_eq!(e.stage(), 2);
}

#[test]
fn wall_blocks_the_straight_route() {
    let mut e = env(TaskKind::PickPlace);
    let s = e.state();
    let x = 0.5;
    for _ in 0..100 {
        e.step(&[x, 0.9, 0.0]).unwrap();
    }
    let s2 = e.state();
    let wall_bottom = pick_place::WALL.centre.y - pick_place::WALL.half.y;
    assert!(
        s2[1] <= wall_bottom - pick_place::GRIPPER_R + 1e-4,
        "gripper went through: {s2:?} from {s:?}"
    );
    assert!((s2[0] - x).abs() < 0.01);
}

#[test]
fn placing_outside_tolerance_is_not_success() {
    // Carry the object to a point 0.04 from the zone centre and release.
    let cfg = SimConfig {
        max_steps: Some(1000),
        ..SimConfig::new(TaskKind::PickPlace)
    };
    let mut e = SimEnv::new(cfg, 0).unwrap();
    let s = e.state();
    let (ox, oy, zx, zy) = (s[4], s[5], s[6], s[7]);
    close_at(&mut e, (ox, oy));
    assert_eq!(e.state()[3], 1.0);
    let side = if zx < 0.5 { 0.12 } else { 0.88 };
    let off = (pick_place::PLACE_TOL + 0.015, 0.0);
    for wp in [(side, 0.3), (side, 0.7), (zx + off.0, zy + off.1)] {
        for _ in 0..80 {
            e.step(&[wp.0, wp.1, 1.0]).unwrap();
        }
    }
    for _ in 0..5 {
        e.step(&[zx + off.0, zy, 0.0]).unwrap();
    }
    let s = e.state();
    assert_eq!(s[3], 0.0, "released");
    let d = ((s[4] - zx).powi(2) + (s[5] - zy).powi(2)).sqrt();
    assert!(
        d > pick_place::PLACE_TOL && d < pick_place::ZONE_R,
        "object {d} from the zone centre"
    );
    for _ in 0..20 {
        let out = e.step(&[zx, 0.97, 0.0]).unwrap();
        assert!(!out.success);
        assert_ne!(out.true_stage, Some(4));
    }
}

#[test]
fn push_moves_the_puck_only_on_contact() {
    let mut e = env(TaskKind::Push);
    let s0 = e.state();
    // Stay where it is: nothing moves.
    for _ in 0..10 {
        e.step(&[s0[0], s0[1]]).unwrap();
    }
    assert_eq!(&e.state()[2..], &s0[2..]);
    // Drive through the puck: it is pushed away and never overlaps the pusher.
    let (px, py) = (s0[2], s0[3]);
    for _ in 0..60 {
        e.step(&[px, py]).unwrap();
        let s = e.state();
        let d = ((s[0] - s[2]).powi(2) + (s[1] - s[3]).powi(2)).sqrt();
        assert!(d >= push::PUSHER_R + push::PUCK_R - 1e-4, "overlap {d}");
    }
    let s = e.state();
    assert!(
        ((s[2] - px).powi(2) + (s[3] - py).powi(2)).sqrt() > 0.02,
        "puck did not move"
    );
}

#[test]
fn tolerance_scale_widens_the_grasp_tolerance() {
    let cfg = SimConfig {
        tolerance_scale: 2.0,
        ..SimConfig::new(TaskKind::PickPlace)
    };
    let mut e = SimEnv::new(cfg, 0).unwrap();
    let s = e.state();
    // 0.03 away: a miss at scale 1 (tolerance 0.02), a grasp at scale 2 (0.04).
    let hit = close_at(&mut e, (s[4] + 0.03, s[5]));
    assert_eq!(hit[3], 1.0);
}

#[test]
fn recovery_demos_show_a_missed_grasp_then_succeed() {
    let clean = generate_demos(&DemoOptions::new(TaskKind::PickPlace, 5, 40)).unwrap();
    let none = generate_demos(&DemoOptions {
        recovery: 0.0,
        ..DemoOptions::new(TaskKind::PickPlace, 5, 40)
    })
    .unwrap();
    assert_eq!(clean, none);
    let all = generate_demos(&DemoOptions {
        recovery: 1.0,
        ..DemoOptions::new(TaskKind::PickPlace, 20, 40)
    })
    .unwrap();
    assert_eq!(
        all.skipped,
        Vec::<u64>::new(),
        "every recovery demo succeeds"
    );
    let b = &all.buffer;
    for e in 0..b.n_episodes() {
        let rows: Vec<&[f32]> = b.episode_range(e).map(|t| b.state_row(t)).collect();
        // Closed and empty at some step, then open again, then holding.
        let miss = rows
            .iter()
            .position(|s| s[2] >= 1.0 && s[3] == 0.0)
            .expect("a missed close");
        let reopen = miss
            + rows[miss..]
                .iter()
                .position(|s| s[2] == 0.0)
                .expect("reopens");
        assert!(
            rows[reopen..].iter().any(|s| s[3] == 1.0),
            "episode {e} grasps after the miss"
        );
        assert!(rows[..miss].iter().all(|s| s[3] == 0.0));
    }
    // Same seeds, same start: the recovery makes each episode longer.
    assert_eq!(&all.seeds[..5], &clean.seeds[..]);
    for e in 0..5 {
        assert!(b.episode_range(e).len() > clean.buffer.episode_range(e).len() + 5);
    }
    let bad = DemoOptions {
        recovery: 1.5,
        ..DemoOptions::new(TaskKind::PickPlace, 1, 0)
    };
    assert!(generate_demos(&bad)
        .unwrap_err()
        .to_string()
        .contains("recovery"));
}

#[test]
fn noisy_demos_are_labelled_drift_and_leave_the_clean_ones_alone() {
    for task in [TaskKind::PickPlace, TaskKind::Push] {
        let clean = generate_demos(&DemoOptions::new(task, 24, 60)).unwrap();
        assert!(clean.buffer.episode_labels.iter().all(|l| l == "clean"));
        let mixed = generate_demos(&DemoOptions {
            noisy: 0.5,
            ..DemoOptions::new(task, 24, 60)
        })
        .unwrap();
        let b = &mixed.buffer;
        assert_eq!(b.episode_labels.len(), b.n_episodes());
        let noisy: Vec<usize> = (0..b.n_episodes())
            .filter(|&e| b.episode_labels[e] == "noisy")
            .collect();
        assert!(
            (6..=18).contains(&noisy.len()),
            "{task:?}: {} of 24 noisy at a fraction of 0.5",
            noisy.len()
        );
        let (mut longer, mut compared) = (0, 0);
        for e in 0..b.n_episodes() {
            let seed = mixed.seeds[e];
            let Some(c) = clean.seeds.iter().position(|&s| s == seed) else {
                continue;
            };
            let rows = |buf: &vadf_api::EpisodeBuffer, i: usize| -> Vec<f32> {
                buf.episode_range(i)
                    .flat_map(|t| buf.action_row(t).to_vec())
                    .collect()
            };
            if noisy.contains(&e) {
                assert_ne!(
                    rows(b, e),
                    rows(&clean.buffer, c),
                    "{task:?} seed {seed} drifts"
                );
                compared += 1;
                longer +=
                    usize::from(b.episode_range(e).len() > clean.buffer.episode_range(c).len());
            } else {
                assert_eq!(
                    rows(b, e),
                    rows(&clean.buffer, c),
                    "{task:?} seed {seed} is clean"
                );
            }
        }
        // Suboptimal: most drifting demos take longer than the clean one of their seed.
        assert!(
            2 * longer > compared,
            "{task:?}: {longer} of {compared} longer"
        );
    }
    let bad = DemoOptions {
        noisy: 1.5,
        ..DemoOptions::new(TaskKind::Push, 1, 0)
    };
    assert!(generate_demos(&bad)
        .unwrap_err()
        .to_string()
        .contains("noisy"));
}
