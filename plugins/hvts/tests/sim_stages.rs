//! The `trajectory` oracle against the simulator's ground truth (issue #6):
//! stages of held-out expert demos (seeds disjoint from the training demos),
//! offline (segmentation of the held-out demo alone) and online
//! (classification from an 8-step state buffer, oldest first, under the
//! forward prior), with the oracle params a user writes in
//! `[scheduler.oracle]`; and the budgets `vadf hvts plan` gets for the demo
//! config's pick-place task from 100 demos.
use vadf_api::testing::fixtures;
use vadf_api::{
    BuildContext, DemoTrace, PluginKind, Registry, StageOracle, StageQuery, TaskContext,
};
use vadf_hvts::trajectory::{TrajectoryOracle, TrajectoryParams};
use vadf_sim::{generate_demos, DemoOptions, TaskKind};

/// `[scheduler.oracle]` for pick-place (state: gripper xy, closure, holding,
/// object xy, zone xy; plugins/sim/README.md).
const PICK_PLACE: &str = r#"
kind = "trajectory"
keypoints = { gripper = [0, 1], object = [4, 5], zone = [6, 7] }
features = ["state(3)", "dist(gripper, object)", "dist(object, zone)"]
gripper_dim = 2
position_dims = [0, 1]
smooth = 5
stage_names = ["reach", "grasp", "transport", "place", "retract"]
"#;

/// `[scheduler.oracle]` for push (state: pusher xy, puck xy, goal xy).
const PUSH: &str = r#"
kind = "trajectory"
keypoints = { pusher = [0, 1], puck = [2, 3], goal = [4, 5] }
features = ["speed(puck)", "dist(puck, goal)"]
position_dims = [0, 1]
smooth = 3
stage_names = ["approach", "push", "align", "retract"]
"#;

fn ctx<'a>(
    reg: &'a Registry,
    state_dim: usize,
    file: &std::path::Path,
    key: &str,
) -> BuildContext<'a> {
    fixtures::context(reg, fixtures::dims(state_dim, 3, 16))
        .with_file(file)
        .with_key(key)
}

/// The oracle from its TOML table, after the plugin's own `validate`.
fn oracle(src: &str, state_dim: usize) -> TrajectoryOracle {
    let reg = Registry::with_builtins().unwrap();
    let mut table: toml::Table = src.parse().unwrap();
    reg.validate(
        &ctx(&reg, state_dim, "test.toml".as_ref(), "scheduler.oracle"),
        PluginKind::StageOracle,
        &table,
    )
    .unwrap();
    table.remove("kind");
    TrajectoryOracle::new(
        toml::Value::Table(table)
            .try_into::<TrajectoryParams>()
            .unwrap(),
    )
}

fn demos(task: TaskKind, seed: u64, n: usize) -> Vec<(DemoTrace, Vec<usize>)> {
    let d = generate_demos(&DemoOptions::new(task, n, seed)).unwrap();
    (0..d.buffer.n_episodes())
        .map(|e| {
            let r = d.buffer.episode_range(e);
            let trace = DemoTrace {
                frames: vec![],
                states: r.clone().map(|t| d.buffer.state_row(t).to_vec()).collect(),
                actions: r.clone().map(|t| d.buffer.action_row(t).to_vec()).collect(),
            };
            (trace, d.stages[r].to_vec())
        })
        .collect()
}

fn accuracy(a: &[usize], b: &[usize]) -> f64 {
    a.iter().zip(b).filter(|(x, y)| x == y).count() as f64 / b.len() as f64
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// Mean (offline, online) frame accuracy on `n` held-out demos from seed
/// 1000, the oracle planned on `n` demos from seed 0.
fn measure(task: TaskKind, src: &str, n: usize) -> (f64, f64) {
    let k = task.stage_names().len();
    let o = oracle(src, task.state_names().len());
    let rt = rt();
    let ctx = TaskContext {
        task: task.instruction().to_string(),
        n_stages: k,
        demos: demos(task, 0, n).into_iter().map(|(d, _)| d).collect(),
    };
    let stages = rt.block_on(o.decompose(&ctx)).unwrap();
    assert_eq!(stages.len(), k);
    let names: Vec<&str> = stages.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, task.stage_names());
    let mut offline = Vec::new();
    let mut online = Vec::new();
    for (d, truth) in demos(task, 1000, n) {
        let (l, _) = o.segment(std::slice::from_ref(&d), k).unwrap();
        offline.push(accuracy(&l[0], &truth));
        let mut current = 0usize;
        let mut pred = Vec::new();
        for step in 0..d.states.len() {
            let lo = (step + 1).saturating_sub(8);
            let q = StageQuery {
                frames: vec![],
                states: d.states[lo..=step].to_vec(),
                step,
                current_stage: Some(current),
            };
            let b = rt.block_on(o.classify(&stages, &q, 3)).unwrap();
            current = stages.iter().position(|x| x.name == b.ranked[0].0).unwrap();
            pred.push(current);
        }
        online.push(accuracy(&pred, &truth));
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    eprintln!(
        "sim {task:?} held-out: offline {offline:.3?} (mean {:.3}), online {online:.3?} (mean {:.3})",
        mean(&offline),
        mean(&online)
    );
    (mean(&offline), mean(&online))
}

#[test]
fn pick_place_stages_recovered_on_held_out_demos() {
    let (off, on) = measure(TaskKind::PickPlace, PICK_PLACE, 6);
    assert!(off >= 0.8, "offline frame accuracy {off:.3}");
    assert!(on >= 0.8, "online frame accuracy {on:.3}");
}

#[test]
fn push_stages_recovered_on_held_out_demos() {
    let (off, on) = measure(TaskKind::Push, PUSH, 6);
    assert!(off >= 0.8, "offline frame accuracy {off:.3}");
    assert!(on >= 0.8, "online frame accuracy {on:.3}");
}

/// What `vadf hvts plan examples/configs/demo.toml` does with these oracle
/// params and the config's 100 demos: precise stages (grasp, place) get
/// high N_d / low N_a, transport the lowest N_d / highest N_a, exactly one
/// hardest stage.
#[test]
fn pick_place_budgets_from_100_demos() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("demo.toml");
    let reg = Registry::with_builtins().unwrap();
    let mut scheduler: toml::Table = format!(
        "kind = \"hvts\"\ntable = \"schedule.toml\"\ntask = {:?}\nn_stages = 5\nblocking = true\n",
        TaskKind::PickPlace.instruction()
    )
    .parse()
    .unwrap();
    scheduler.insert(
        "oracle".into(),
        toml::Value::Table(PICK_PLACE.parse().unwrap()),
    );
    let ctx = ctx(&reg, 8, &file, "scheduler");
    let demos: Vec<DemoTrace> = demos(TaskKind::PickPlace, 0, 100)
        .into_iter()
        .map(|(d, _)| d)
        .collect();
    let table = vadf_hvts::plan_for_config(&ctx, &scheduler, demos, true).unwrap();
    eprintln!("{}", vadf_hvts::show(&table));
    assert!(dir.path().join("schedule.toml").is_file());
    let b = &table.budgets;
    let r = &table.ranges;
    let hardest: Vec<usize> = (0..b.len())
        .filter(|&i| vadf_hvts::budgets::is_hardest(&b[i], r))
        .collect();
    assert_eq!(hardest.len(), 1, "{b:?}");
    assert!(
        hardest[0] == 1 || hardest[0] == 3,
        "hardest: {}",
        b[hardest[0]].name
    );
    for precise in [1, 3] {
        for free in [0, 2, 4] {
            assert!(
                b[precise].n_denoise_steps > b[free].n_denoise_steps,
                "{b:?}"
            );
            assert!(b[precise].n_action_steps < b[free].n_action_steps, "{b:?}");
        }
    }
    for (i, x) in b.iter().enumerate().filter(|(i, _)| *i != 2) {
        assert!(
            b[2].n_denoise_steps < x.n_denoise_steps,
            "transport vs {i}: {b:?}"
        );
        assert!(
            b[2].n_action_steps > x.n_action_steps,
            "transport vs {i}: {b:?}"
        );
    }
}
