//! The `trajectory` oracle recovers known stages of held-out synthetic
//! pick-place demos (≥ 80% frame accuracy), offline and online.
mod common;

use vadf_api::testing::fixtures;
use vadf_api::{BudgetRanges, OracleData, StageOracle, StageQuery, TaskContext};
use vadf_hvts::table;
use vadf_hvts::trajectory::{Prototype, TrajectoryOracle, TrajectoryParams};

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

fn oracle() -> TrajectoryOracle {
    TrajectoryOracle::new(TrajectoryParams {
        stage_names: Some(common::STAGES.iter().map(|s| s.to_string()).collect()),
        ..TrajectoryParams::default()
    })
}

fn task(seeds: std::ops::Range<u64>) -> TaskContext {
    TaskContext {
        task: "pick up the cube and place it in the target zone".into(),
        n_stages: 5,
        demos: seeds.map(|s| common::demo(s).0).collect(),
    }
}

#[test]
fn offline_segmentation_matches_ground_truth() {
    let o = oracle();
    let t = task(0..6);
    let (labels, _) = o.segment(&t.demos, 5).unwrap();
    for (i, l) in labels.iter().enumerate() {
        let truth = common::demo(i as u64).1;
        let acc = common::accuracy(l, &truth);
        let b = |v: &[usize]| {
            (1..v.len())
                .filter(|&t| v[t] != v[t - 1])
                .collect::<Vec<_>>()
        };
        assert!(
            acc >= 0.8,
            "demo {i}: frame accuracy {acc:.3}; boundaries {:?} vs truth {:?}",
            b(l),
            b(&truth)
        );
    }
    // Held-out demos segmented on their own.
    for s in 100..106 {
        let (d, truth) = common::demo(s);
        let (l, _) = o.segment(&[d], 5).unwrap();
        let acc = common::accuracy(&l[0], &truth);
        eprintln!("held-out demo {s}: offline frame accuracy {acc:.3}");
        assert!(acc >= 0.8, "held-out demo {s}: frame accuracy {acc:.3}");
    }
}

#[test]
fn online_classification_on_held_out_demos() {
    let o = oracle();
    let rt = rt();
    let t = task(0..6);
    let stages = rt.block_on(o.decompose(&t)).unwrap();
    assert_eq!(stages.len(), 5);
    assert_eq!(stages[1].name, "grasp");
    let buffer = 8;
    let mut total = 0.0;
    for s in 200..206u64 {
        let (d, truth) = common::demo(s);
        let mut current = 0usize;
        let mut pred = Vec::new();
        for step in 0..d.states.len() {
            let lo = (step + 1).saturating_sub(buffer);
            let q = StageQuery {
                frames: vec![],
                states: d.states[lo..=step].to_vec(),
                step,
                current_stage: Some(current),
            };
            let b = rt.block_on(o.classify(&stages, &q, 3)).unwrap();
            assert!(b.ranked.len() <= 3);
            let sum: f32 = b.ranked.iter().map(|r| r.1).sum();
            assert!(sum <= 1.0 + 1e-4);
            current = stages.iter().position(|x| x.name == b.ranked[0].0).unwrap();
            pred.push(current);
        }
        let acc = common::accuracy(&pred, &truth);
        assert!(
            acc >= 0.8,
            "held-out demo {s}: online frame accuracy {acc:.3}"
        );
        total += acc;
    }
    eprintln!("mean online frame accuracy: {:.3}", total / 6.0);
}

#[test]
fn budgets_follow_measured_difficulty() {
    let o = oracle();
    let rt = rt();
    let t = task(0..6);
    let stages = rt.block_on(o.decompose(&t)).unwrap();
    let r = BudgetRanges {
        n_action_steps: [8, 15],
        n_denoise_steps: [20, 40],
    };
    let b = rt.block_on(o.assign(&t, &stages, &r)).unwrap();
    vadf_hvts::budgets::check(&stages, &b, &r).unwrap();
    let hardest = b
        .iter()
        .position(|x| vadf_hvts::budgets::is_hardest(x, &r))
        .unwrap();
    assert!(
        hardest == 1 || hardest == 3,
        "hardest = {}",
        stages[hardest].name
    );
    // Precise stages (grasp, place) get more denoising and shorter execution than free motion.
    for precise in [1, 3] {
        for free in [0, 2, 4] {
            assert!(
                b[precise].n_denoise_steps > b[free].n_denoise_steps,
                "{b:?}"
            );
            assert!(b[precise].n_action_steps <= b[free].n_action_steps, "{b:?}");
        }
    }
}

#[test]
fn bad_inputs_are_clear_errors() {
    let o = oracle();
    let rt = rt();
    let e = rt
        .block_on(o.decompose(&TaskContext {
            task: "t".into(),
            n_stages: 5,
            demos: vec![],
        }))
        .unwrap_err()
        .to_string();
    assert!(e.contains("at least one demo"), "{e}");
    let short = vadf_api::DemoTrace {
        frames: vec![],
        states: vec![vec![0.0; 4]; 3],
        actions: vec![vec![0.0; 4]; 3],
    };
    let e = rt
        .block_on(o.decompose(&TaskContext {
            task: "t".into(),
            n_stages: 5,
            demos: vec![short],
        }))
        .unwrap_err()
        .to_string();
    assert!(e.contains("too few for 5 stages"), "{e}");
    let no_sig = vec![vadf_api::StageTemplate {
        name: "a".into(),
        description: "x".into(),
        signature: None,
    }];
    let q = StageQuery {
        states: vec![vec![0.0; 4]],
        ..StageQuery::default()
    };
    let e = rt
        .block_on(o.classify(&no_sig, &q, 2))
        .unwrap_err()
        .to_string();
    assert!(e.contains("trajectory signature"), "{e}");
}

#[test]
fn signature_round_trip_and_gripper_detection() {
    let o = oracle();
    let t = task(0..3);
    let (_, protos) = o.segment(&t.demos, 5).unwrap();
    assert_eq!(protos[0].layout.gripper_dim, Some(3));
    for p in &protos {
        let back = Prototype::from_signature(&p.to_signature().unwrap()).unwrap();
        assert_eq!(&back, p);
    }
    let sig: serde_json::Value =
        serde_json::from_str(protos[0].to_signature().unwrap().as_str()).unwrap();
    let decode = |v: &serde_json::Value| {
        Prototype::from_signature(&OracleData::new(v.to_string())).unwrap_err()
    };
    // Another codec version is named as such.
    let mut other = sig.clone();
    other["version"] = 2.into();
    assert!(decode(&other).contains("signature version 2 is not 3"));
    // A decoded prototype must fit its layout: one mean per column.
    let mut short = sig.clone();
    short["prototype"]["mean"].as_array_mut().unwrap().pop();
    let e = decode(&short);
    assert!(e.contains("means but the layout gives"), "{e}");
    let mut zero = sig.clone();
    zero["prototype"]["std"][0] = 0.0.into();
    assert!(decode(&zero).contains("not positive"));
    assert!(Prototype::from_signature(&OracleData::new("[2.0]")).is_err());
}

#[test]
fn tables_round_trip_on_disk_and_old_ones_are_refused() {
    let o = oracle();
    let rt = rt();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.toml");
    let r = BudgetRanges {
        n_action_steps: [8, 15],
        n_denoise_steps: [20, 40],
    };
    // what a `vadf hvts plan` killed mid-write left (pid 4194999 cannot exist)
    std::fs::write(dir.path().join(".t.toml.tmp-4194999-0"), "format = 2\n[[st").unwrap();
    let planned = table::plan(&o, &task(0..3), &r, &path, false).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains("format = 2"), "{text}");
    let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(names.len(), 1, "only the table, its dead temp removed");
    let loaded = table::load(&path).unwrap();
    assert_eq!(loaded, planned);
    // The loaded table classifies on its own.
    let (d, _) = common::demo(300);
    let q = StageQuery {
        states: d.states[..8].to_vec(),
        current_stage: Some(0),
        ..StageQuery::default()
    };
    rt.block_on(o.classify(&loaded.stages, &q, 2)).unwrap();
    // A table of format 1 (no `format` key, float-list signatures) or of an
    // unknown format says how to re-plan it.
    let v1 = text
        .replace("format = 2\n", "")
        .lines()
        .map(|l| match l.starts_with("signature = ") {
            true => "signature = [2.0, 3.0, 3.0]",
            false => l,
        })
        .collect::<Vec<_>>()
        .join("\n");
    for (body, want) in [
        (v1, "older vadf (table format 1)"),
        (
            text.replace("format = 2", "format = 3"),
            "table format 3 is not",
        ),
    ] {
        std::fs::write(&path, body).unwrap();
        let e = table::load(&path).unwrap_err().to_string();
        assert!(
            e.contains(want) && e.contains("re-plan with `vadf hvts plan CONFIG --force`"),
            "{e}"
        );
    }
    // Errors in the rest of the file still point at the line.
    std::fs::write(
        &path,
        text.replace("n_denoise_steps = ", "n_denoise_step = "),
    )
    .unwrap();
    let e = table::load(&path).unwrap_err().to_string();
    assert!(
        e.contains("unknown field `n_denoise_step`") && e.contains("line"),
        "{e}"
    );
}

fn build_ctx(reg: &vadf_api::Registry, state_dim: usize) -> vadf_api::BuildContext<'_> {
    fixtures::context(reg, fixtures::dims(state_dim, 3, 16))
        .with_file("demo.toml")
        .with_key("scheduler.oracle")
}

#[test]
fn relation_params_validate_with_clear_errors() {
    let reg = vadf_api::Registry::with_builtins().unwrap();
    let ctx = build_ctx(&reg, 8);
    let validate = |src: &str| {
        let t: toml::Table = format!("kind = \"trajectory\"\n{src}").parse().unwrap();
        reg.validate(&ctx, vadf_api::PluginKind::StageOracle, &t)
            .map_err(|e| e.to_string())
    };
    let kp = "keypoints = { gripper = [0, 1], object = [4, 5], zone = [6, 7] }\n";
    validate(&format!(
        "{kp}features = [\"state(3)\", \"dist(gripper, object)\", \"speed(object)\", \"speed\"]"
    ))
    .unwrap();
    // (params, what the message must say)
    for (src, want) in [
        (
            format!("{kp}features = [\"dist(gripper, cube)\"]"),
            vec![
                "scheduler.oracle.features",
                "unknown keypoint `cube`",
                "declared keypoints: gripper, object, zone",
            ],
        ),
        (
            "features = [\"dist(gripper, object)\"]".to_string(),
            vec!["unknown keypoint `gripper`", "no keypoints are declared"],
        ),
        (
            format!("{kp}features = [\"speed(cube)\"]"),
            vec!["`speed(cube)`: unknown keypoint `cube`"],
        ),
        (
            "keypoints = { gripper = [0, 1], zone = [6, 9] }\nfeatures = [\"dist(gripper, zone)\"]"
                .to_string(),
            vec![
                "scheduler.oracle.keypoints.zone",
                "state index 9 is out of range",
                "8 values",
            ],
        ),
        (
            format!("{kp}features = [\"state(8)\"]"),
            vec!["`state(8)`", "state index 8 is out of range"],
        ),
        (
            format!("{kp}gripper_dim = 12"),
            vec!["scheduler.oracle.gripper_dim", "state index 12"],
        ),
        (
            "keypoints = { a = [0, 1], b = [2, 3, 4] }\nfeatures = [\"dist(a, b)\"]".to_string(),
            vec!["keypoint `a` has 2 coordinates but `b` has 3"],
        ),
        (
            format!("{kp}features = [\"dist(gripper)\"]"),
            vec!["dist takes two keypoint names"],
        ),
        (
            format!("{kp}features = [\"distance(gripper, object)\"]"),
            vec!["unknown feature `distance(gripper, object)`", "dist(A, B)"],
        ),
        (
            "keypoints = { a = [] }".to_string(),
            vec!["keypoints.a", "no state indices"],
        ),
        (format!("{kp}dist_floor = 0.0"), vec!["dist_floor", "> 0"]),
    ] {
        let e = validate(&src).expect_err(&src);
        for w in want {
            assert!(e.contains(w), "`{src}`: {e} lacks {w:?}");
        }
    }
}

#[test]
fn relation_layout_checked_against_the_demos_and_round_trips() {
    let rt = rt();
    // Synthetic states are [x, y, z, gripper]: a keypoint at dims 4..6 does not fit.
    let bad = TrajectoryOracle::new(
        toml::from_str::<TrajectoryParams>(
            "keypoints = { hand = [0, 1, 2], goal = [4, 5, 6] }\nfeatures = [\"dist(hand, goal)\"]",
        )
        .unwrap(),
    );
    let e = rt
        .block_on(bad.decompose(&task(0..2)))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("keypoints.goal")
            && e.contains("state index 4 is out of range")
            && e.contains("4 values"),
        "{e}"
    );
    let o = TrajectoryOracle::new(
        toml::from_str::<TrajectoryParams>(
            "keypoints = { hand = [0, 1, 2], origin = [3, 3, 3] }\nfeatures = [\"gripper\", \"dist(hand, origin)\", \"speed(hand)\", \"state(3)\", \"velocity\"]",
        )
        .unwrap(),
    );
    let (labels, protos) = o.segment(&task(0..3).demos, 5).unwrap();
    assert_eq!(labels.len(), 3);
    // gripper 1 + dist 1 + speed(hand) 1 + state 1 + velocity 3 (x, y, z: all but the gripper)
    assert_eq!(protos[0].layout.n_cols(), 7);
    for p in &protos {
        let sig = p.to_signature().unwrap();
        let back = Prototype::from_signature(&sig).unwrap();
        assert_eq!(&back, p);
        let cut = OracleData::new(&sig.as_str()[..sig.as_str().len() - 1]);
        assert!(Prototype::from_signature(&cut).is_err());
    }
    // A table from these prototypes classifies a query; a too-short state is refused.
    let stages = rt.block_on(o.decompose(&task(0..3))).unwrap();
    let (d, _) = common::demo(300);
    let q = StageQuery {
        states: d.states[..8].to_vec(),
        current_stage: Some(0),
        ..StageQuery::default()
    };
    let b = rt.block_on(o.classify(&stages, &q, 2)).unwrap();
    assert_eq!(b.ranked.len(), 2);
    assert!(b
        .ranked
        .iter()
        .all(|(n, p)| stages.iter().any(|s| &s.name == n) && *p > 0.0));
    assert!(b.ranked.iter().map(|r| r.1).sum::<f32>() <= 1.0 + 1e-4);
    let q = StageQuery {
        states: vec![vec![0.0; 3]],
        ..StageQuery::default()
    };
    let e = rt
        .block_on(o.classify(&stages, &q, 2))
        .unwrap_err()
        .to_string();
    assert!(e.contains("reads dim 3"), "{e}");
}
