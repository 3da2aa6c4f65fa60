//! The `vlm` stage oracle in closed loop: what a VLM of a given speed and
//! accuracy buys HVTS. A VLM server double on the real wire format (the
//! bench binary `benches/hvts_vlm.rs` starts one) answers every online
//! classification from the simulator's ground truth: it finds the step whose
//! frame is the request's last image (frames go on the wire unresampled,
//! [`FRAME`] × [`FRAME`]) and names that step's true stage with probability
//! `accuracy`, another stage (uniformly) otherwise.
//!
//! The delay is robot time when the oracle does not block: the reply is held
//! until the robot has executed `delay × control_hz` more steps (the
//! simulator runs faster than real time, so a wall-clock delay would mean
//! nothing). With `blocking`, the reply is held `delay` seconds of wall time,
//! which the control loop waits out: that stall is the oracle column.
//! Every setting is judged on the control thread: stall-free when the
//! oracle's time per chunk stays under [`STALL_SHARE`] of the policy's.
use std::collections::VecDeque;
use std::hash::{DefaultHasher, Hash, Hasher};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use vadf_api::{Observation, Result, RobotIo, RobotSpec, StepOutcome, VadfError};
use vadf_runtime::eval::interval::difference;
use vadf_runtime::rollout::EpisodeRecord;

use super::hvts::{self, Role};
use crate::report::{self, tables::success_cell, ReportRow};

/// Delays per classification, seconds.
pub const DELAYS: [f64; 3] = [0.3, 1.0, 3.0];
/// Probabilities of naming the true stage.
pub const ACCURACIES: [f64; 3] = [1.0, 0.9, 0.7];
/// Side of the frames the robot renders and the provider sends as they are.
pub const FRAME: u32 = 112;
/// Oracle time per chunk on the control thread, as a share of the policy's,
/// under which a setting does not stall the loop.
pub const STALL_SHARE: f64 = 0.05;
/// Longest a non-blocking reply is held waiting for the robot (wall time).
const HOLD_CAP: Duration = Duration::from_secs(60);
/// The words of the classification prompt that tell it from the offline steps.
const CLASSIFY_MARK: &str = "Which stage is the robot in";

/// One VLM the benchmark simulates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Setting {
    /// Seconds per classification.
    pub delay_s: f64,
    /// Probability of naming the true stage.
    pub accuracy: f64,
    /// The scheduler waits for each classification.
    pub blocking: bool,
}

impl Setting {
    /// Every delay × accuracy without blocking, then every delay blocking at accuracy 1.
    pub fn grid() -> Vec<Setting> {
        let free = DELAYS.iter().flat_map(|&delay_s| {
            ACCURACIES.iter().map(move |&accuracy| Setting {
                delay_s,
                accuracy,
                blocking: false,
            })
        });
        let blocking = DELAYS.iter().map(|&delay_s| Setting {
            delay_s,
            accuracy: 1.0,
            blocking: true,
        });
        free.chain(blocking).collect()
    }

    /// `VLM 1 s, p = 0.9, non-blocking`.
    pub fn label(&self) -> String {
        format!(
            "VLM {} s, p = {}, {}",
            self.delay_s,
            self.accuracy,
            if self.blocking {
                "blocking"
            } else {
                "non-blocking"
            }
        )
    }

    fn slug(&self) -> String {
        format!(
            "vlm-{}ms-p{}-{}",
            (self.delay_s * 1e3).round(),
            (self.accuracy * 100.0).round(),
            if self.blocking { "blocking" } else { "free" }
        )
    }
}

/// Hash of a frame's size and pixels.
pub fn frame_hash(width: u32, height: u32, rgb: &[u8]) -> u64 {
    let mut h = DefaultHasher::new();
    (width, height, rgb).hash(&mut h);
    h.finish()
}

struct Seen {
    hash: u64,
    seed: u64,
    step: usize,
    stage: Option<usize>,
}

#[derive(Default)]
struct Board {
    seed: u64,
    step: usize,
    seen: VecDeque<Seen>,
}

/// What the robot showed step by step, shared by [`TruthRobot`] (writes)
/// and [`Responder`] (reads). One robot at a time: the benchmark runs one worker.
#[derive(Default)]
pub struct Truth {
    board: Mutex<Board>,
    moved: Condvar,
}

/// Steps remembered (a reply is for a frame at most this old).
const REMEMBERED: usize = 1024;

impl Truth {
    fn lock(&self) -> std::sync::MutexGuard<'_, Board> {
        self.board.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn record(
        &self,
        seed: u64,
        step: usize,
        obs: &Observation,
        stage: Option<usize>,
    ) -> Result<()> {
        let f = obs.image.as_ref().ok_or_else(|| {
            VadfError::invalid(
                "[robot]",
                "the closed-loop VLM benchmark needs camera frames: set `obs_image = true`",
            )
        })?;
        let mut b = self.lock();
        b.seed = seed;
        b.step = step;
        b.seen.push_back(Seen {
            hash: frame_hash(f.width, f.height, &f.data),
            seed,
            step,
            stage,
        });
        while b.seen.len() > REMEMBERED {
            b.seen.pop_front();
        }
        drop(b);
        self.moved.notify_all();
        Ok(())
    }

    /// The latest step that showed this frame: `(seed, step, true stage)`.
    fn find(&self, hash: u64) -> Option<(u64, usize, Option<usize>)> {
        let b = self.lock();
        b.seen
            .iter()
            .rev()
            .find(|s| s.hash == hash)
            .map(|s| (s.seed, s.step, s.stage))
    }

    /// Waits until episode `seed` reaches `step`, another episode starts, or [`HOLD_CAP`].
    fn wait_for(&self, seed: u64, step: usize) {
        let start = Instant::now();
        let mut b = self.lock();
        while b.seed == seed && b.step < step && start.elapsed() < HOLD_CAP {
            b = self
                .moved
                .wait_timeout(b, Duration::from_millis(50))
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }
}

/// A robot that tells [`Truth`] what it showed at every step and its true stage.
pub struct TruthRobot {
    inner: Box<dyn RobotIo>,
    truth: Arc<Truth>,
    seed: u64,
    step: usize,
}

impl TruthRobot {
    /// Wraps `inner` (which must render frames).
    pub fn new(inner: Box<dyn RobotIo>, truth: Arc<Truth>) -> Self {
        TruthRobot {
            inner,
            truth,
            seed: 0,
            step: 0,
        }
    }
}

impl RobotIo for TruthRobot {
    fn spec(&self) -> &RobotSpec {
        self.inner.spec()
    }

    fn reset(&mut self, seed: u64) -> Result<Observation> {
        let obs = self.inner.reset(seed)?;
        (self.seed, self.step) = (seed, 0);
        self.truth.record(seed, 0, &obs, None)?;
        Ok(obs)
    }

    fn act(&mut self, action: &[f32]) -> Result<StepOutcome> {
        let out = self.inner.act(action)?;
        self.step += 1;
        self.truth
            .record(self.seed, self.step, &out.observation, out.true_stage)?;
        Ok(out)
    }

    fn safe_stop(&mut self) -> Result<()> {
        self.inner.safe_stop()
    }
}

/// Answers classifications for one [`Setting`] from [`Truth`].
pub struct Responder {
    truth: Arc<Truth>,
    stages: Vec<String>,
    setting: Setting,
    control_hz: f64,
}

impl Responder {
    /// A responder naming `stages` (the table's, which are the robot's true stages in order).
    pub fn new(truth: Arc<Truth>, stages: Vec<String>, setting: Setting, control_hz: f64) -> Self {
        Responder {
            truth,
            stages,
            setting,
            control_hz,
        }
    }

    /// The reply to a request whose text is `prompt` and whose last image is
    /// `(width, height, rgb)`, after the setting's delay. `Err` says why the
    /// request cannot be answered (the server sends it as an HTTP error).
    pub fn answer(
        &self,
        prompt: &str,
        last: (u32, u32, &[u8]),
    ) -> std::result::Result<String, String> {
        if !prompt.contains(CLASSIFY_MARK) {
            return Err("this double answers online classifications only: plan the table before the benchmark".into());
        }
        let (w, h, rgb) = last;
        let (seed, step, stage) = self
            .truth
            .find(frame_hash(w, h, rgb))
            .ok_or("the last image is no frame the robot showed in its last steps")?;
        // A reset reports no stage: episodes start in the first.
        let truth = stage.unwrap_or(0);
        let k = self.stages.len();
        let draw = {
            let mut hh = DefaultHasher::new();
            (seed, step, "accuracy").hash(&mut hh);
            hh.finish()
        };
        let correct = ((draw >> 11) as f64 / (1u64 << 53) as f64) < self.setting.accuracy;
        let named = if correct || k < 2 {
            truth
        } else {
            (truth + 1 + (draw as usize) % (k - 1)) % k
        };
        if self.setting.blocking {
            std::thread::sleep(Duration::from_secs_f64(self.setting.delay_s));
        } else {
            let steps = (self.setting.delay_s * self.control_hz).ceil() as usize;
            self.truth.wait_for(seed, step + steps);
        }
        let mut reply = format!("{}: 0.9", self.stages[named]);
        if k > 1 {
            reply.push_str(&format!("\n{}: 0.1", self.stages[(named + 1) % k]));
        }
        Ok(reply)
    }
}

/// Where the benchmark's VLM listens and how to give it a responder.
pub trait Endpoint {
    /// The provider's `base_url` (OpenAI format, with `/v1`).
    fn base_url(&self) -> String;
    /// Answers the following requests with `responder`.
    fn serve(&self, responder: Arc<Responder>);
}

/// Chunks whose believed stage is the true one at the chunk's start, among
/// chunks with a known truth (`stages`: the robot's stage names in order).
pub fn stage_accuracy(episodes: &[EpisodeRecord], stages: &[String]) -> f64 {
    let known: Vec<_> = episodes
        .iter()
        .flat_map(|e| &e.chunks)
        .filter_map(|c| Some((c.stage.as_deref()?, stages.get(c.true_stage?)?)))
        .collect();
    let right = known.iter().filter(|(b, t)| b == t).count();
    right as f64 / known.len().max(1) as f64
}

/// One setting's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VlmRow {
    /// The simulated VLM.
    pub setting: Setting,
    /// The evaluation row (success, latencies).
    pub row: ReportRow,
    /// Chunks whose believed stage was the true one, among chunks with a known truth.
    pub stage_accuracy: f64,
    /// Chunks noting a classification that missed its deadline.
    pub late: usize,
    /// Newcombe's 95% interval of success − the trajectory-oracle HVTS row's.
    pub success_difference: [f64; 2],
    /// Oracle time per chunk on the control thread under [`STALL_SHARE`] of the policy's.
    pub stall_free: bool,
}

impl VlmRow {
    /// Judges one setting's episodes against the trajectory-oracle reference.
    pub fn judge(
        setting: Setting,
        row: ReportRow,
        episodes: &[EpisodeRecord],
        stages: &[String],
        reference: &ReportRow,
    ) -> Self {
        let late = episodes
            .iter()
            .flat_map(|e| &e.chunks)
            .filter(|c| c.note.as_deref().is_some_and(|n| n.contains("missed the")))
            .count();
        let n = |r: &ReportRow| r.episodes * r.checkpoints;
        VlmRow {
            setting,
            stage_accuracy: stage_accuracy(episodes, stages),
            late,
            success_difference: difference(
                row.successes,
                n(&row),
                reference.successes,
                n(reference),
            ),
            stall_free: row.scheduler_ms.mean <= STALL_SHARE * row.chunk_latency_ms.mean,
            row,
        }
    }
}

/// The benchmark's result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct VlmBench {
    /// Checkpoint evaluated.
    pub checkpoint: PathBuf,
    /// Robot control rate, Hz (robot-time delays are in its steps).
    pub control_hz: f64,
    /// The twin (fixed DDPM-50) and HVTS with the trajectory oracle.
    pub reference: Vec<ReportRow>,
    /// [`stage_accuracy`] of HVTS with the trajectory oracle.
    pub reference_accuracy: f64,
    /// One row per simulated VLM.
    pub rows: Vec<VlmRow>,
    /// Wall time of the whole benchmark, seconds.
    pub seconds: f64,
}

impl VlmBench {
    /// The result as Markdown.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# `cargo bench --bench hvts_vlm`: the VLM oracle in closed loop\n\nCheckpoint `{}`; robot at {} Hz; {:.1} min. Reference rows (same seeds; the trajectory oracle's stage accuracy {:.0}%):\n\n{}\n",
            self.checkpoint.display(),
            self.control_hz,
            self.seconds / 60.0,
            100.0 * self.reference_accuracy,
            report::rows_markdown(&self.reference)
        );
        s.push_str("Each VLM setting: the double names the true stage of the classified frame with probability p; non-blocking replies arrive `delay × control_hz` robot steps later, blocking ones stall the control loop for `delay` of wall time. Δ success against HVTS with the trajectory oracle (Newcombe 95%). Stall-free: oracle ms per chunk on the control thread ≤ 5% of the policy's.\n\n| setting | episodes | success | Δ success vs trajectory oracle | stage accuracy | late | policy ms/chunk | oracle ms/chunk | control ms/episode | chunks/episode | stall-free |\n|---|---:|---|---|---:|---:|---:|---:|---:|---:|---|\n");
        for r in &self.rows {
            let [lo, hi] = r.success_difference;
            s.push_str(&format!(
                "| {} | {} | {} | [{:+.1}, {:+.1}] | {:.0}% | {} | {:.1} | {:.1} | {:.0} | {:.1} | {} |\n",
                r.setting.label(),
                r.row.episodes,
                success_cell(&r.row),
                100.0 * lo,
                100.0 * hi,
                100.0 * r.stage_accuracy,
                r.late,
                r.row.chunk_latency_ms.mean,
                r.row.scheduler_ms.mean,
                r.row.control_ms.mean,
                r.row.chunks_per_episode.mean,
                if r.stall_free { "yes" } else { "**no**" }
            ));
        }
        s
    }
}

/// How much of the benchmark to run.
#[derive(Debug, Clone)]
pub struct VlmBenchOptions {
    /// Episodes per non-blocking setting and per reference row.
    pub episodes: usize,
    /// Episodes per blocking setting (each classification stalls for its delay).
    pub blocking_episodes: usize,
    /// The settings (default [`Setting::grid`]).
    pub settings: Vec<Setting>,
}

/// The table at `key` of `t`, or an error naming it.
fn sub<'a>(t: &'a mut toml::Table, key: &str) -> Result<&'a mut toml::Table> {
    t.get_mut(key)
        .and_then(|r| r.as_table_mut())
        .ok_or_else(|| VadfError::invalid(format!("[{key}]"), "the benchmark needs this table"))
}

/// `[robot]` rendering [`FRAME`]-sized frames, `[eval]` with one worker (one
/// robot: [`Truth`] follows one), `[scheduler].table` at `table` (planned by
/// the benchmark, not the config's own).
fn bench_config(t: &mut toml::Table, table: &Path) -> Result<()> {
    let robot = sub(t, "robot")?;
    robot.insert("obs_image".into(), true.into());
    robot.insert("image_size".into(), i64::from(FRAME).into());
    sub(t, "eval")?.insert("workers".into(), 1.into());
    sub(t, "scheduler")?.insert("table".into(), table.display().to_string().into());
    Ok(())
}

/// The config's `[[eval.variants]]` reduced to `keep`, in that order.
fn keep_variants(t: &mut toml::Table, keep: Vec<toml::Table>) -> Result<()> {
    let keep = keep.into_iter().map(toml::Value::Table).collect();
    sub(t, "eval")?.insert("variants".into(), toml::Value::Array(keep));
    Ok(())
}

/// The scheduler overrides of one setting: its blocking mode, a deadline
/// longer than the longest delay, the `vlm` oracle over the double.
fn vlm_scheduler(s: &Setting, base_url: &str) -> toml::Table {
    let text = format!(
        "blocking = {}\ndeadline_ms = 10000\n[oracle]\nkind = \"vlm\"\n[oracle.vlm]\nkind = \"openai\"\nbase_url = {}\nmodel = \"vlm-double\"\ntimeout_s = 30.0\nmax_retries = 0\nimage = {{ size = {FRAME}, min_pixels = {px}, max_pixels = {px} }}\n",
        s.blocking,
        toml::Value::from(base_url),
        px = FRAME * FRAME,
    );
    toml::from_str(&text).expect("the overrides are valid TOML")
}

/// The config's baseline (fixed DDPM-50) and its DDPM HVTS variant, as
/// `[[eval.variants]]` tables; the HVTS one inherits the benchmark's table.
fn reference_variants(
    comp: &vadf_runtime::Composition,
    t: &toml::Table,
) -> Result<Vec<toml::Table>> {
    let (_, roles) = hvts::variant_roles(comp)?;
    let i = roles
        .iter()
        .position(|r| *r == Role::Hvts { twin: 0 })
        .ok_or_else(|| {
            VadfError::invalid(
                "eval.variants",
                "no HVTS variant whose twin is the first variant (fixed DDPM-50)",
            )
        })?;
    let all = t
        .get("eval")
        .and_then(|e| e.get("variants"))
        .and_then(|v| v.as_array())
        .ok_or_else(|| VadfError::invalid("eval.variants", "the benchmark needs them"))?;
    let table = |j: usize| {
        all.get(j)
            .and_then(|v| v.as_table())
            .cloned()
            .unwrap_or_default()
    };
    let mut hvts_v = table(i);
    if let Some(s) = hvts_v.get_mut("scheduler").and_then(|s| s.as_table_mut()) {
        s.remove("table");
    }
    Ok(vec![table(0), hvts_v])
}

/// Runs the reference rows and every setting on `checkpoint`, writing
/// `bench-hvts-vlm.md`/`.json` and each run's evaluation files into `out`.
pub fn bench_vlm(
    config: &Path,
    checkpoint: &Path,
    opts: &VlmBenchOptions,
    out: &Path,
    allow: &vadf_runtime::AllowList,
    endpoint: &dyn Endpoint,
) -> Result<VlmBench> {
    if opts.episodes == 0 || opts.blocking_episodes == 0 {
        return Err(VadfError::invalid("episodes", "must be at least 1"));
    }
    // A bad checkpoint is said before the tables are planned.
    vadf_runtime::checkpoint::read_config(checkpoint)?;
    let started = Instant::now();
    let out = std::path::absolute(out).map_err(|e| VadfError::io(out, e))?;
    let table = out.join("schedule.toml");
    let truth = Arc::new(Truth::default());
    let wrap = |robot: Box<dyn RobotIo>| -> vadf_runtime::Result<Box<dyn RobotIo>> {
        Ok(Box::new(TruthRobot::new(robot, truth.clone())))
    };
    // The reference: the baseline and its DDPM HVTS variant, nothing else.
    let ref_dir = out.join("reference");
    let mut variants = Vec::new();
    let full = hvts::compose(config, opts.episodes, &ref_dir, allow, |t| {
        bench_config(t, &table)
    })?;
    let comp = hvts::compose(config, opts.episodes, &ref_dir, allow, |t| {
        bench_config(t, &table)?;
        variants = reference_variants(&full, t)?;
        keep_variants(t, variants.clone())
    })?;
    crate::cli::hvts::plan_all(&comp, 10, true)?;
    let control_hz = comp
        .registry
        .build_robot(
            &comp.context("robot")?,
            comp.require("robot", "the benchmark")?,
        )?
        .spec()
        .control_hz;
    let reference =
        report::evaluate_checkpoints_with(&comp, &[checkpoint.to_path_buf()], &ref_dir, &wrap)?;
    let stages: Vec<String> = vadf_hvts::table::load(&table)?
        .stages
        .into_iter()
        .map(|s| s.name)
        .collect();
    let reference_accuracy = stage_accuracy(&hvts::episodes_by_variant(&reference)[1], &stages);
    let mut rows = Vec::new();
    for setting in &opts.settings {
        let n = if setting.blocking {
            opts.blocking_episodes
        } else {
            opts.episodes
        };
        let dir = out.join(setting.slug());
        let comp = hvts::compose(config, n, &dir, allow, |t| {
            bench_config(t, &table)?;
            let mut v = variants[1].clone();
            let sched = vadf_runtime::eval::inherit(
                v.get("scheduler")
                    .and_then(|s| s.as_table())
                    .unwrap_or(&toml::Table::new()),
                &vlm_scheduler(setting, &endpoint.base_url()),
            );
            // A blocking VLM stalls the loop for longer than a control
            // period: the stall is what this setting measures, so the
            // config's `control_hz` check (which refuses it) is lifted,
            // where the variant inherits it too.
            let mut sched = sched;
            if setting.blocking {
                sched.remove("control_hz");
                sub(t, "scheduler")?.remove("control_hz");
            }
            v.insert("label".into(), setting.label().into());
            v.insert("scheduler".into(), sched.into());
            keep_variants(t, vec![v])
        })?;
        endpoint.serve(Arc::new(Responder::new(
            truth.clone(),
            stages.clone(),
            *setting,
            control_hz,
        )));
        let eval =
            report::evaluate_checkpoints_with(&comp, &[checkpoint.to_path_buf()], &dir, &wrap)?;
        let episodes = hvts::episodes_by_variant(&eval).remove(0);
        rows.push(VlmRow::judge(
            *setting,
            eval.rows[0].clone(),
            &episodes,
            &stages,
            &reference.rows[1],
        ));
    }
    let bench = VlmBench {
        checkpoint: checkpoint.to_path_buf(),
        control_hz,
        reference: reference.rows,
        reference_accuracy,
        rows,
        seconds: started.elapsed().as_secs_f64(),
    };
    report::write_text(&out.join("bench-hvts-vlm.md"), &bench.markdown())?;
    report::write_json(&out.join("bench-hvts-vlm.json"), &bench)?;
    Ok(bench)
}

#[cfg(test)]
mod tests {
    use super::*;
    use vadf_api::RgbFrame;
    use vadf_runtime::eval::interval::wilson;
    use vadf_runtime::eval::MeanStd;

    const STAGES: [&str; 3] = ["approach", "push", "retract"];

    fn obs(shade: u8) -> Observation {
        Observation {
            state: vec![0.0],
            image: Some(RgbFrame::new(2, 2, vec![shade; 12]).unwrap()),
            points: None,
        }
    }

    fn responder(truth: &Arc<Truth>, delay_s: f64, accuracy: f64, blocking: bool) -> Responder {
        let setting = Setting {
            delay_s,
            accuracy,
            blocking,
        };
        Responder::new(
            truth.clone(),
            STAGES.map(String::from).to_vec(),
            setting,
            10.0,
        )
    }

    const PROMPT: &str = "... Which stage is the robot in at the last image? ...";

    #[test]
    fn the_responder_names_the_classified_frames_true_stage_with_probability_p() {
        let truth = Arc::new(Truth::default());
        // Steps 0..100 of episode 7, each its own frame, stage = step % 3.
        for step in 0..100usize {
            truth
                .record(7, step, &obs(step as u8), Some(step % 3))
                .unwrap();
        }
        let ask = |r: &Responder, step: usize| {
            let (w, h, rgb) = (2, 2, vec![step as u8; 12]);
            r.answer(PROMPT, (w, h, &rgb)).unwrap()
        };
        let first = |reply: String| {
            reply
                .lines()
                .next()
                .unwrap()
                .split(':')
                .next()
                .unwrap()
                .to_string()
        };
        let exact = responder(&truth, 0.0, 1.0, false);
        assert!((0..100).all(|s| first(ask(&exact, s)) == STAGES[s % 3]));
        assert!(
            ask(&exact, 4).contains("push: 0.9\nretract: 0.1"),
            "{}",
            ask(&exact, 4)
        );
        let never = responder(&truth, 0.0, 0.0, false);
        assert!((0..100).all(|s| first(ask(&never, s)) != STAGES[s % 3]));
        let mostly = responder(&truth, 0.0, 0.7, false);
        let right = (0..100)
            .filter(|&s| first(ask(&mostly, s)) == STAGES[s % 3])
            .count();
        assert!((55..=85).contains(&right), "{right} of 100 at p = 0.7");
        // What it cannot answer, it says.
        let e = exact
            .answer("Decompose the task", (2, 2, &[1; 12]))
            .unwrap_err();
        assert!(e.contains("online classifications only"), "{e}");
        let e = exact.answer(PROMPT, (2, 2, &[250; 12])).unwrap_err();
        assert!(e.contains("no frame the robot showed"), "{e}");
    }

    #[test]
    fn a_non_blocking_reply_waits_for_robot_steps_a_blocking_one_for_wall_time() {
        let truth = Arc::new(Truth::default());
        truth.record(1, 0, &obs(0), None).unwrap();
        // 0.3 s at 10 Hz: held until step 3 of the same episode.
        let r = responder(&truth, 0.3, 1.0, false);
        let t = truth.clone();
        let robot = std::thread::spawn(move || {
            for step in 1..=3usize {
                std::thread::sleep(Duration::from_millis(100));
                t.record(1, step, &obs(step as u8), Some(0)).unwrap();
            }
        });
        let t0 = Instant::now();
        let reply = r.answer(PROMPT, (2, 2, &[0; 12])).unwrap();
        let waited = t0.elapsed();
        robot.join().unwrap();
        assert!(
            reply.starts_with("approach: 0.9"),
            "a reset counts as the first stage: {reply}"
        );
        assert!(waited >= Duration::from_millis(290), "{waited:?}");
        // A new episode releases a reply held for the old one.
        let t = truth.clone();
        let next = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            t.record(2, 0, &obs(9), None).unwrap();
        });
        let t0 = Instant::now();
        r.answer(PROMPT, (2, 2, &[3; 12])).unwrap();
        next.join().unwrap();
        assert!(t0.elapsed() < Duration::from_secs(5));
        let b = responder(&truth, 0.2, 1.0, true);
        let t0 = Instant::now();
        b.answer(PROMPT, (2, 2, &[9; 12])).unwrap();
        assert!(t0.elapsed() >= Duration::from_millis(195));
    }

    fn row(chunk_ms: f64, oracle_ms: f64) -> ReportRow {
        let m = |x: f64| MeanStd::of(&[x]);
        ReportRow {
            label: "VLM".into(),
            checkpoints: 1,
            episodes: 50,
            success: m(0.9),
            successes: 45,
            success_ci: wilson(45, 50),
            early_success: m(0.5),
            mean_denoise_steps: m(30.0),
            mean_action_steps: m(10.0),
            chunk_latency_ms: m(chunk_ms),
            episode_latency_ms: m(20.0 * chunk_ms),
            scheduler_ms: m(oracle_ms),
            control_ms: m(20.0 * (chunk_ms + oracle_ms)),
            chunks_per_episode: m(20.0),
            chunk_hz: m(1e3 / chunk_ms),
            speedup: m(1.0),
            episode_speedup: m(1.0),
        }
    }

    #[test]
    fn a_stalling_oracle_is_not_stall_free_and_beliefs_are_scored_against_the_truth() {
        let stages: Vec<String> = STAGES.map(String::from).to_vec();
        let chunk =
            |stage: &str, truth: usize, note: Option<&str>| vadf_runtime::rollout::ChunkRecord {
                step: 0,
                stage: Some(stage.into()),
                true_stage: Some(truth),
                n_action_steps: 8,
                n_denoise_steps: 30,
                latency_ms: 10.0,
                scheduler_ms: 0.0,
                stall_ms: 0.0,
                skipped_actions: 0,
                note: note.map(String::from),
            };
        let ep = EpisodeRecord {
            seed: 0,
            success: true,
            early_success: true,
            steps: 24,
            max_reward: 1.0,
            chunks: vec![
                chunk("approach", 0, None),
                chunk(
                    "approach",
                    1,
                    Some("stage oracle x missed the 10000 ms deadline"),
                ),
                chunk("push", 1, None),
                chunk("push", 2, None),
            ],
        };
        let reference = row(10.0, 0.1);
        // A blocking 1 s VLM every chunk: 1000 ms of oracle per 10 ms of policy.
        let v = VlmRow::judge(
            Setting {
                delay_s: 1.0,
                accuracy: 1.0,
                blocking: true,
            },
            row(10.0, 1000.0),
            std::slice::from_ref(&ep),
            &stages,
            &reference,
        );
        assert!(!v.stall_free);
        assert_eq!((v.stage_accuracy, v.late), (0.5, 1));
        let v = VlmRow::judge(
            Setting {
                delay_s: 1.0,
                accuracy: 1.0,
                blocking: false,
            },
            row(10.0, 0.2),
            &[ep],
            &stages,
            &reference,
        );
        assert!(v.stall_free && v.success_difference[0] < 0.0 && v.success_difference[1] > 0.0);
        let md = VlmBench {
            checkpoint: "ck".into(),
            control_hz: 10.0,
            reference: vec![reference.clone(), reference],
            reference_accuracy: 0.8,
            rows: vec![v],
            seconds: 60.0,
        }
        .markdown();
        assert!(
            md.contains("stage accuracy 80%")
                && md.contains("| VLM 1 s, p = 1, non-blocking | 50 |")
                && md.contains("| 50% | 1 |"),
            "{md}"
        );
    }
}
