//! The `vlm` stage oracle over a VLM that answers with fuzz input: every
//! reply goes through the oracle's sanitising, JSON repair, validation,
//! corrective retry and fallback, for the three steps (decomposition, budget
//! assignment, online classification). The input's first byte picks K
//! (2..=7); the rest, split at NUL bytes, are the replies, given in turn
//! (and again from the first when they run out). Whatever the VLM says,
//! decomposition and assignment succeed (an unusable reply ends in the
//! heuristic fallback) with results that pass the `StageOracle` conformance
//! checks; classification may fail (the scheduler keeps its stage) but what
//! it returns passes them too; nothing panics.
#![no_main]
use std::sync::{Arc, Mutex, OnceLock};

use libfuzzer_sys::fuzz_target;
use vadf_api::testing::conformance::stage_oracle::{check_belief, check_budgets, check_stages};
use vadf_api::{
    async_trait, BudgetRanges, Decoding, DemoTrace, RgbFrame, StageOracle, StageQuery, TaskContext,
    Vlm, VlmReply, VlmRequest,
};
use vadf_hvts::VlmOracle;

/// A VLM whose replies are the fuzz input's, in turn.
struct Replay {
    replies: Vec<String>,
    next: Mutex<usize>,
}

#[async_trait]
impl Vlm for Replay {
    fn describe(&self) -> String {
        "fuzz/replay".into()
    }
    async fn chat(&self, _request: &VlmRequest) -> vadf_api::Result<VlmReply> {
        let mut i = self.next.lock().unwrap();
        let text = self.replies[*i % self.replies.len()].clone();
        *i += 1;
        Ok(VlmReply { text, usage: None })
    }
}

fn task(n_stages: usize) -> TaskContext {
    let frame = RgbFrame::new(4, 4, vec![128; 4 * 4 * 3]).unwrap();
    TaskContext {
        task: "pick up the red cube and place it in the green zone".into(),
        n_stages,
        demos: vec![DemoTrace {
            frames: vec![frame; 8],
            states: vec![vec![0.0; 3]; 8],
            actions: vec![vec![0.0; 3]; 8],
        }],
    }
}

fuzz_target!(|data: &[u8]| {
    vadf_fuzz::caught_panics_are_errors();
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    let rt = RT.get_or_init(|| {
        tokio::runtime::Builder::new_current_thread()
            .build()
            .expect("a tokio runtime")
    });
    let Some((&k, rest)) = data.split_first() else {
        return;
    };
    let replies: Vec<String> = String::from_utf8_lossy(rest)
        .split('\0')
        .map(str::to_string)
        .collect();
    let vlm = Arc::new(Replay {
        replies,
        next: Mutex::new(0),
    });
    let oracle = VlmOracle::new(vlm, Decoding::default(), 2, 2);
    let ranges = BudgetRanges {
        n_action_steps: [8, 16],
        n_denoise_steps: [20, 40],
    };
    let task = task(2 + k as usize % 6);
    let broke = |what: &str, e: &dyn std::fmt::Display| -> ! {
        panic!("the vlm oracle broke its contract in {what} on a fuzzed reply: {e}")
    };
    rt.block_on(async {
        let stages = oracle
            .decompose(&task)
            .await
            .unwrap_or_else(|e| broke("decompose (no fallback)", &e));
        check_stages(&stages, task.n_stages).unwrap_or_else(|e| broke("decompose", &e));
        let budgets = oracle
            .assign(&task, &stages, &ranges)
            .await
            .unwrap_or_else(|e| broke("assign (no fallback)", &e));
        check_budgets(&stages, &budgets, &ranges).unwrap_or_else(|e| broke("assign", &e));
        let demo = &task.demos[0];
        for (current, top_k) in [(None, 1), (Some(stages.len() - 1), 2), (Some(0), 3)] {
            let query = StageQuery {
                frames: demo.frames.clone(),
                states: demo.states.clone(),
                step: demo.states.len() - 1,
                current_stage: current,
            };
            if let Ok(belief) = oracle.classify(&stages, &query, top_k).await {
                check_belief(&stages, &belief, top_k).unwrap_or_else(|e| broke("classify", &e));
            }
        }
    });
});
