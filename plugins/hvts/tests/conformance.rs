//! Every plugin of the crate against the conformance suites: the
//! `trajectory` oracle on sim demos, the `vlm` oracle over an in-process
//! VLM that answers each of the paper's three prompts, the `fixed`
//! scheduler, and the `hvts` scheduler on a table planned from sim demos.
use std::sync::Arc;

use vadf_api::testing::conformance::{scheduler, stage_oracle};
use vadf_api::testing::fixtures;
use vadf_api::{
    async_trait, BudgetRanges, BuildContext, ContentPart, Decoding, DemoTrace, Observation,
    Registry, Result, TaskContext, Vlm, VlmReply, VlmRequest,
};
use vadf_hvts::VlmOracle;
// linked, so their plugins are registered
use vadf_sim as _;

const TASK: &str = "pick up the cube and place it in the bin";

fn ctx(reg: &Registry) -> BuildContext<'_> {
    fixtures::context(reg, fixtures::dims(8, 3, 16))
}

/// Demos of the sim's pick-place task through the `sim-expert` dataset.
fn demos(reg: &Registry, episodes: usize, with_frames: bool) -> Vec<DemoTrace> {
    let table = format!(
        "kind = \"sim-expert\"\ntask = \"pick-place\"\nepisodes = {episodes}\n\
         with_frames = {with_frames}\nimage_size = 16"
    )
    .parse()
    .unwrap();
    let d = reg.build_dataset(&ctx(reg), &table).unwrap();
    let b = d.load().unwrap();
    (0..b.n_episodes()).map(|e| d.demo(&b, e)).collect()
}

fn task(demos: Vec<DemoTrace>, n_stages: usize) -> TaskContext {
    TaskContext {
        task: TASK.into(),
        n_stages,
        demos,
    }
}

#[tokio::test]
async fn trajectory_oracle_conforms() {
    let reg = Registry::with_builtins().unwrap();
    let table = "kind = \"trajectory\"".parse().unwrap();
    let o = reg
        .build_stage_oracle(&ctx(&reg).with_key("scheduler.oracle"), &table)
        .unwrap();
    let t = task(demos(&reg, 3, false), 5);
    stage_oracle::assert_conforms(o.as_ref(), &t, &BudgetRanges::default()).await;
}

/// A VLM answering the decompose, assign and classify prompts with fixed,
/// well-formed replies for three stages.
struct ThreeStages;

#[async_trait]
impl Vlm for ThreeStages {
    fn describe(&self) -> String {
        "in-process/three-stages".into()
    }

    async fn chat(&self, request: &VlmRequest) -> Result<VlmReply> {
        let prompt: String = request
            .parts
            .iter()
            .filter_map(|p| match p {
                ContentPart::Text(t) => Some(t.as_str()),
                ContentPart::Image(_) => None,
            })
            .collect();
        let text = if prompt.contains("most recent camera frames") {
            "grasp: 0.7\nplace: 0.3"
        } else if prompt.contains("The task consists of these stages") {
            r#"[{"name": "reach", "n_action_steps": 16, "num_inference_steps": 20},
                {"name": "grasp", "n_action_steps": 8, "num_inference_steps": 40},
                {"name": "place", "n_action_steps": 12, "num_inference_steps": 30}]"#
        } else {
            r#"[{"name": "reach", "description": "move above the cube"},
                {"name": "grasp", "description": "close the gripper on the cube"},
                {"name": "place", "description": "lower the cube into the bin"}]"#
        };
        Ok(VlmReply {
            text: text.into(),
            usage: None,
        })
    }
}

#[tokio::test]
async fn vlm_oracle_conforms() {
    let reg = Registry::with_builtins().unwrap();
    let o = VlmOracle::new(Arc::new(ThreeStages), Decoding::default(), 4, 2);
    let t = task(demos(&reg, 1, true), 3);
    stage_oracle::assert_conforms(&o, &t, &BudgetRanges::default()).await;
}

fn observations(demo: &DemoTrace) -> Vec<Observation> {
    demo.states
        .iter()
        .take(40)
        .map(|s| Observation {
            state: s.clone(),
            image: None,
            points: None,
        })
        .collect()
}

#[test]
fn fixed_scheduler_conforms() {
    let reg = Registry::with_builtins().unwrap();
    let c = ctx(&reg);
    let mut s = reg
        .build_scheduler(
            &c,
            &"kind = \"fixed\"\nn_denoise_steps = 10".parse().unwrap(),
        )
        .unwrap();
    let obs: Vec<Observation> = (0..20).map(|i| fixtures::observation(8, None, i)).collect();
    scheduler::assert_conforms(s.as_mut(), &c.policy, &obs, 1);
}

#[test]
fn hvts_scheduler_conforms() {
    let reg = Registry::with_builtins().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let c = ctx(&reg)
        .with_file(dir.path().join("run.toml"))
        .with_key("scheduler");
    // blocking: each classification is awaited, so plans are deterministic
    let table: vadf_api::toml::Table = format!(
        "kind = \"hvts\"\ntable = \"schedule.toml\"\ntask = {TASK:?}\nn_stages = 4\n\
         blocking = true\nevery_m = 3"
    )
    .parse()
    .unwrap();
    let demos = demos(&reg, 3, false);
    vadf_hvts::plan_for_config(&c, &table, demos.clone(), true).unwrap();
    let mut s = reg.build_scheduler(&c, &table).unwrap();
    scheduler::assert_conforms(s.as_mut(), &c.policy, &observations(&demos[0]), 2);
}
