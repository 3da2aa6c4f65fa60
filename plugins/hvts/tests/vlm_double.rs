//! The `vlm` oracle and the hvts scheduler against the loopback VLM test
//! double (OpenAI and Ollama wire formats): requests carry the images,
//! parameters and prompts; scripted replies cover every kind of malformed
//! answer, HTTP 500, slow replies past the deadline and connection refused.
//! In every case planning finishes, the scheduler keeps producing budgets,
//! and the log says what happened.
use std::io::Write;
use std::sync::{Arc, Mutex, OnceLock};

use vadf_api::{
    BudgetRanges, Decoding, DemoTrace, Observation, RgbFrame, Scheduler, StageOracle, TaskContext,
    Vlm,
};
use vadf_hvts::{table, HvtsScheduler, TrackerConfig, VlmOracle};
use vadf_openai::{OpenAiParams, OpenAiVlm};
use vadf_test_double::{
    openai_images, openai_text, png_size, refused_url, Scripted, VlmTestDouble, Wire,
};
use vadf_vlm_common::ImageOptions;

#[derive(Clone)]
struct Buf(Arc<Mutex<Vec<u8>>>);
impl Write for Buf {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Everything logged by this test binary so far (all threads).
fn log() -> String {
    static LOG: OnceLock<Arc<Mutex<Vec<u8>>>> = OnceLock::new();
    let buf = LOG.get_or_init(|| {
        let b = Arc::new(Mutex::new(Vec::new()));
        let w = b.clone();
        tracing_subscriber::fmt()
            .with_env_filter("vadf=debug")
            .with_ansi(false)
            .with_writer(move || Buf(w.clone()))
            .init();
        b
    });
    String::from_utf8_lossy(&buf.lock().unwrap()).into_owned()
}

fn openai(base_url: String) -> Arc<dyn Vlm> {
    Arc::new(
        OpenAiVlm::new(OpenAiParams {
            base_url,
            model: "qwen2-vl-7b-instruct".into(),
            api_key_env: None,
            timeout_s: 30.0,
            max_retries: 2,
            backoff_ms: 1,
            max_backoff_ms: 4,
            max_images: None,
            image: ImageOptions::default(),
        })
        .unwrap(),
    )
}

fn oracle(vlm: Arc<dyn Vlm>) -> VlmOracle {
    VlmOracle::new(
        vlm,
        Decoding {
            seed: Some(11),
            ..Decoding::default()
        },
        8,
        2,
    )
}

fn frame(v: u8) -> RgbFrame {
    RgbFrame::new(64, 48, vec![v; 64 * 48 * 3]).unwrap()
}

fn task() -> TaskContext {
    TaskContext {
        task: "pick up the red cube and place it in the green zone".into(),
        n_stages: 5,
        demos: vec![DemoTrace {
            frames: (0..20).map(|i| frame(i * 10)).collect(),
            states: vec![vec![0.0; 3]; 20],
            actions: vec![vec![0.0; 3]; 20],
        }],
    }
}

fn ranges() -> BudgetRanges {
    BudgetRanges {
        n_action_steps: [8, 15],
        n_denoise_steps: [20, 40],
    }
}

const STAGES_OK: &str = "Here is the decomposition you asked for:\n```json\n[\n  {\"name\": \"reach_cube\", \"description\": \"move above the red cube\"},\n  {\"name\": \"Grasp Cube\", \"description\": \"descend and close the gripper on the cube\",},\n  {\"name\": \"transport_cube\", \"description\": \"carry the cube to the zone\"},\n  {\"name\": \"place_cube\", \"description\": \"lower and release the cube in the zone\"},\n  {\"name\": \"retract\", \"description\": \"move the gripper away\"},\n]\n```\nLet me know if you need more.<|im_end|>";

const STAGES_FOUR: &str = "[{\"name\": \"reach\", \"description\": \"a\"}, {\"name\": \"grasp\", \"description\": \"b\"}, {\"name\": \"move\", \"description\": \"c\"}, {\"name\": \"place\", \"description\": \"d\"}]";

const BUDGETS_MESSY: &str = "Sure.\n[{'name': 'reach_cube', 'n_action_steps': 15, 'num_inference_steps': 20},\n {'name': 'grasp_cube', 'n_action_steps': 8, 'num_inference_steps': 40},\n {'name': 'transport_cube', 'n_action_steps': '14', 'num_inference_steps': 24},\n {'name': 'place_cube', 'n_action_steps': 8, 'num_inference_steps': 40},\n {'name': 'retract', 'n_action_steps': 99, 'num_inference_steps': 21},]";

#[test]
fn plan_over_openai_sends_keyframes_repairs_replies_and_reuses_the_table() {
    let _ = log();
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.push([
        Scripted::text(STAGES_FOUR),
        Scripted::text(STAGES_OK),
        Scripted::text(BUDGETS_MESSY),
    ]);
    let o = oracle(openai(d.base_url()));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("schedules/pick.toml");
    let t = table::plan(&o, &task(), &ranges(), &path, false).unwrap();

    let reqs = d.requests();
    assert_eq!(reqs.len(), 3);
    // Decomposition: 8 uniformly sampled keyframes, preprocessed to 448x448, then the prompt.
    let imgs = openai_images(&reqs[0]);
    assert_eq!(imgs.len(), 8);
    for u in &imgs {
        assert_eq!(png_size(u).unwrap(), (448, 448));
    }
    let p0 = openai_text(&reqs[0]);
    assert!(
        p0.contains("pick up the red cube") && p0.contains("exactly 5 consecutive stages"),
        "{p0}"
    );
    assert!(p0.contains("expert in robotic manipulation"));
    assert_eq!(reqs[0]["seed"], 11);
    assert!((reqs[0]["temperature"].as_f64().unwrap() - 0.1).abs() < 1e-6);
    // The rejected 4-stage answer is retried with the problem stated.
    assert!(openai_text(&reqs[1])
        .contains("previous answer was rejected: expected exactly 5 stages, got 4"));
    // Assignment: text only, with the stages and the ranges.
    let p2 = openai_text(&reqs[2]);
    assert!(openai_images(&reqs[2]).is_empty());
    assert!(
        p2.contains("grasp_cube: descend") && p2.contains("[8, 15]") && p2.contains("[20, 40]"),
        "{p2}"
    );

    let names: Vec<&str> = t.stages.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "reach_cube",
            "grasp_cube",
            "transport_cube",
            "place_cube",
            "retract"
        ]
    );
    vadf_hvts::budgets::check(&t.stages, &t.budgets, &t.ranges).unwrap();
    assert_eq!(
        t.budgets[1].budget(),
        vadf_api::Budget {
            n_action_steps: 8,
            n_denoise_steps: 40
        }
    );
    assert_eq!(t.budgets[3].n_denoise_steps, 39, "second hardest lowered");
    assert_eq!(t.budgets[4].n_action_steps, 15, "clamped");
    assert_eq!(t.budgets[2].n_action_steps, 14, "read from a string");
    assert!(t.oracle.starts_with("vlm/openai/"));

    let l = log();
    for what in [
        "expected exactly 5 stages, got 4",
        "removed code fence",
        "removed trailing comma",
        "removed stray token `<|im_end|>`",
        "dropped text around the JSON",
        "normalised stage name \"Grasp Cube\"",
        "replaced single quotes",
        "read n_action_steps from the string \"14\"",
        "clamped N_a 99",
        "2 stages had the hardest budget; kept `grasp_cube`",
    ] {
        assert!(l.contains(what), "log lacks {what:?}:\n{l}");
    }

    // The file is human-readable, reused, and shown.
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.starts_with("# HVTS schedule table") && text.contains("[[budgets]]"));
    let again = table::plan(&o, &task(), &ranges(), &path, false).unwrap();
    assert_eq!(again, t);
    assert_eq!(d.requests().len(), 3, "reused without asking the VLM");
    let shown = table::show(&t);
    assert!(
        shown.contains("grasp_cube") && shown.contains("hardest") && shown.contains("N_d"),
        "{shown}"
    );
    // A table for another task is refused unless forced.
    let mut other = task();
    other.task = "open the drawer".into();
    let e = table::plan(&o, &other, &ranges(), &path, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--force"), "{e}");
}

#[test]
fn unusable_replies_fall_back_to_the_heuristic() {
    let _ = log();
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.push([
        Scripted::text("I'm sorry, I can't see any robot."),
        Scripted::text("[{\"name\": oops}]"),
        // Assignment: all stages equal.
        Scripted::text("[{\"name\":\"approach\",\"n_action_steps\":12,\"num_inference_steps\":30},{\"name\":\"grasp_or_contact\",\"n_action_steps\":12,\"num_inference_steps\":30},{\"name\":\"transport\",\"n_action_steps\":12,\"num_inference_steps\":30},{\"name\":\"place_or_align\",\"n_action_steps\":12,\"num_inference_steps\":30},{\"name\":\"release_and_retract\",\"n_action_steps\":12,\"num_inference_steps\":30}]"),
    ]);
    let o = oracle(openai(d.base_url()));
    let dir = tempfile::tempdir().unwrap();
    let t = table::plan(&o, &task(), &ranges(), &dir.path().join("t.toml"), false).unwrap();
    assert_eq!(t.stages[0].name, "approach");
    assert_eq!(
        t.budgets,
        vadf_hvts::budgets::heuristic(&t.stages, &t.ranges)
    );
    let l = log();
    assert!(l.contains("no JSON list in the reply"), "{l}");
    assert!(
        l.contains("using the heuristic fallback stages approach, grasp_or_contact"),
        "{l}"
    );
    assert!(
        l.contains(
            "all stages had the same budget (N_a = 12, N_d = 30); used the heuristic fallback"
        ),
        "{l}"
    );
}

#[test]
fn plan_survives_a_dead_server() {
    let _ = log();
    let o = oracle(openai(format!("{}/v1", refused_url())));
    let dir = tempfile::tempdir().unwrap();
    let t = table::plan(&o, &task(), &ranges(), &dir.path().join("t.toml"), false).unwrap();
    assert_eq!(t.stages.len(), 5);
    vadf_hvts::budgets::check(&t.stages, &t.budgets, &t.ranges).unwrap();
    let l = log();
    assert!(
        l.contains("cannot connect") && l.contains("VLM call failed (attempt 2/2)"),
        "{l}"
    );
}

fn table_for_online() -> vadf_api::ScheduleTable {
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.push([Scripted::text(STAGES_OK), Scripted::text(BUDGETS_MESSY)]);
    let o = oracle(openai(d.base_url()));
    let dir = tempfile::tempdir().unwrap();
    table::plan(&o, &task(), &ranges(), &dir.path().join("t.toml"), false).unwrap()
}

fn obs(i: usize) -> Observation {
    Observation {
        state: vec![i as f32],
        image: Some(frame((i * 20) as u8)),
        points: None,
    }
}

#[test]
fn online_tracking_over_openai_survives_every_failure_kind() {
    let _ = log();
    let tb = table_for_online();
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.push([
        Scripted::text("grasp_cube: 0.9\nreach_cube: 0.1"),
        Scripted::text("```\n- Transport Cube: 85%\n- grasp_cube: 15%\n```<|im_end|>"),
        Scripted::text("I am not sure what is happening in these images."),
        Scripted::Status(500, "CUDA out of memory".into()),
        Scripted::Status(500, "CUDA out of memory".into()),
        Scripted::Status(500, "CUDA out of memory".into()),
        Scripted::delayed(60_000, Scripted::text("retract: 1.0")),
        Scripted::text("place_cube: 0.95\nretract: 0.05"),
    ]);
    let cfg = TrackerConfig {
        every_m: 2,
        buffer_len: 3,
        top_k: 3,
        gap: 0.2,
        deadline_ms: 3_000,
        max_failures: 3,
        blocking: true,
    };
    let mut s =
        HvtsScheduler::new(tb.clone(), Arc::new(oracle(openai(d.base_url()))), cfg, 5).unwrap();
    s.reset(5).unwrap();
    let mut plans = Vec::new();
    for step in 0..12 {
        s.observe(step, &obs(step)).unwrap();
        if step % 2 == 1 {
            plans.push(s.plan(step).unwrap());
        }
    }
    let stage = |i: usize| plans[i].stage.clone().unwrap();
    assert_eq!(stage(0), "grasp_cube");
    assert_eq!(plans[0].budget, tb.budgets[1].budget());
    assert_eq!(stage(1), "transport_cube");
    assert_eq!(plans[1].budget, tb.budgets[2].budget());
    // Unusable reply: the last stage stands.
    assert_eq!(stage(2), "transport_cube");
    assert!(
        plans[2]
            .note
            .as_ref()
            .unwrap()
            .contains("no `stage_name: probability` line"),
        "{:?}",
        plans[2].note
    );
    // HTTP 500 retried twice, then a failure; the stage stands.
    assert_eq!(stage(3), "transport_cube");
    assert!(
        plans[3].note.as_ref().unwrap().contains("HTTP 500"),
        "{:?}",
        plans[3].note
    );
    // Slow reply past the deadline: third failure in a row, safe budget.
    assert_eq!(plans[4].budget, tb.ranges.safe());
    assert!(
        plans[4]
            .note
            .as_ref()
            .unwrap()
            .contains("missed the 3000 ms deadline"),
        "{:?}",
        plans[4].note
    );
    // Recovery.
    assert_eq!(stage(5), "place_cube");
    assert_eq!(plans[5].budget, tb.budgets[3].budget());

    // Each classification carried the recent frames, oldest first, at 448x448.
    let reqs = d.requests();
    let imgs = openai_images(&reqs[1]);
    assert_eq!(imgs.len(), 3);
    assert_eq!(png_size(&imgs[0]).unwrap(), (448, 448));
    let txt = openai_text(&reqs[1]);
    assert!(
        txt.contains("oldest first")
            && txt.contains("last believed to be in stage `grasp_cube`")
            && txt.contains("3 most likely"),
        "{txt}"
    );

    let l = log();
    for what in [
        "read a percentage",
        "attempt 1/3 failed",
        "giving up after 3 attempts",
        "missed the 3000 ms deadline",
        "switching to the safe budget",
        "leaving the safe budget",
    ] {
        assert!(l.contains(what), "log lacks {what:?}");
    }
}

#[test]
fn online_tracking_with_the_server_gone_uses_the_safe_budget() {
    let _ = log();
    let tb = table_for_online();
    let cfg = TrackerConfig {
        every_m: 1,
        buffer_len: 2,
        top_k: 2,
        gap: 0.2,
        deadline_ms: 5_000,
        max_failures: 2,
        blocking: true,
    };
    let mut s = HvtsScheduler::new(
        tb.clone(),
        Arc::new(oracle(openai(format!("{}/v1", refused_url())))),
        cfg,
        0,
    )
    .unwrap();
    s.reset(0).unwrap();
    let mut last = None;
    for step in 0..4 {
        s.observe(step, &obs(step)).unwrap();
        let p = s.plan(step).unwrap();
        assert!(tb.ranges.contains(p.budget));
        last = Some(p);
    }
    let p = last.unwrap();
    assert_eq!(p.budget, tb.ranges.safe());
    assert_eq!(p.stage.as_deref(), Some("reach_cube"));
    assert!(s.stats().failed >= 2);
    assert!(log().contains("cannot connect"));
}

#[test]
fn vlm_oracle_over_ollama() {
    let _ = log();
    let d = VlmTestDouble::start(Wire::Ollama);
    d.push([
        Scripted::text(STAGES_OK),
        Scripted::text(BUDGETS_MESSY),
        Scripted::text("place_cube: 0.7\ntransport_cube: 0.3"),
    ]);
    let vlm: Arc<dyn Vlm> = Arc::new(
        vadf_ollama::OllamaVlm::new(vadf_ollama::OllamaParams {
            base_url: d.base_url(),
            model: "qwen2.5vl:7b".into(),
            timeout_s: 30.0,
            max_retries: 1,
            backoff_ms: 1,
            max_backoff_ms: 2,
            max_images: Some(4),
            keep_alive: None,
            image: ImageOptions::default(),
        })
        .unwrap(),
    );
    let o = oracle(vlm);
    let dir = tempfile::tempdir().unwrap();
    let t = table::plan(&o, &task(), &ranges(), &dir.path().join("t.toml"), false).unwrap();
    assert_eq!(t.stages.len(), 5);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let q = vadf_api::StageQuery {
        frames: (0..3).map(|i| frame(i * 40)).collect(),
        states: vec![],
        step: 9,
        current_stage: Some(2),
    };
    let b = rt.block_on(o.classify(&t.stages, &q, 2)).unwrap();
    assert_eq!(b.ranked[0].0, "place_cube");
    let reqs = d.requests();
    let imgs = reqs[0]["messages"][1]["images"].as_array().unwrap();
    assert_eq!(imgs.len(), 4, "max_images = 4 thins the 8 keyframes");
    assert_eq!(png_size(imgs[0].as_str().unwrap()).unwrap(), (448, 448));
    assert_eq!(
        reqs[2]["messages"][1]["images"].as_array().unwrap().len(),
        3
    );
    assert_eq!(reqs[2]["options"]["num_predict"], 1024);
    assert!(reqs[2]["messages"][1]["content"]
        .as_str()
        .unwrap()
        .contains("stage_name: probability"));
    assert!(o.usage().prompt_tokens > 0);
}
