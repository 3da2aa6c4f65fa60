//! `vadf bench denoiser`: forward and chunk latency of a backbone (and, for
//! an image policy, its image encoder's), against PyTorch eager on the same
//! weights, measured side by side in one run.

use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};
use vadf_api::{Denoiser, NoiseScheduler, ObsBatch, Result};

use vadf_runtime::Composition;

use super::stats::median_ms;
use crate::cli::inspect::sorted_variables;

/// One timed case of the denoiser benchmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Case name, e.g. `forward b=1` or `chunk ddpm-100`.
    pub case: String,
    /// Median milliseconds, this runtime.
    pub rust_ms: f64,
    /// Median milliseconds, PyTorch eager, when it ran.
    pub torch_ms: Option<f64>,
}

impl Timing {
    /// rust / torch (below 1: faster than PyTorch).
    pub fn ratio(&self) -> Option<f64> {
        self.torch_ms.map(|t| self.rust_ms / t)
    }
}

/// Random observations (frames in `[0, 1]` when the policy has images) and
/// a sample for a backbone's shapes.
pub fn random_inputs(comp: &Composition, batch: i64) -> (ObsBatch, Tensor) {
    let p = &comp.config.policy;
    let opts = (Kind::Float, tch::Device::Cpu);
    let to = p.n_obs_steps as i64;
    let obs = ObsBatch {
        state: Tensor::randn([batch, to, p.state_dim as i64], opts),
        image: p
            .image_size
            .map(|[h, w]| Tensor::rand([batch, to, 3, h as i64, w as i64], opts)),
        points: None,
    };
    let sample = Tensor::randn([batch, p.horizon as i64, p.action_dim as i64], opts);
    (obs, sample)
}

/// Forward latency of the denoiser at a batch size.
pub fn time_forward(
    comp: &Composition,
    denoiser: &dyn Denoiser,
    batch: i64,
    iters: usize,
) -> Result<f64> {
    let _guard = tch::no_grad_guard();
    let (obs, sample) = random_inputs(comp, batch);
    let t = Tensor::full([batch], 10, (Kind::Int64, tch::Device::Cpu));
    median_ms(3, iters, || {
        let cond = denoiser.encode(&obs, false)?;
        denoiser.predict(&sample, &t, &cond, false).map(|_| ())
    })
}

/// Latency of encoding a batch of observations (`encode` alone: for an image
/// policy, `batch × n_obs_steps` frames through the image encoder).
pub fn time_encode(
    comp: &Composition,
    denoiser: &dyn Denoiser,
    batch: i64,
    iters: usize,
) -> Result<f64> {
    let _guard = tch::no_grad_guard();
    let (obs, _) = random_inputs(comp, batch);
    median_ms(3, iters, || denoiser.encode(&obs, false).map(|_| ()))
}

/// Latency of producing one chunk with `n_d` reverse steps (batch 1): the
/// denoiser's own [`Denoiser::prepare`] (what the policy runs) when
/// `prepared`, else `predict` per step ([`vadf_api::prepare_plain`]).
pub fn time_chunk(
    comp: &Composition,
    denoiser: &dyn Denoiser,
    noise: &dyn NoiseScheduler,
    n_d: usize,
    iters: usize,
    prepared: bool,
) -> Result<f64> {
    let _guard = tch::no_grad_guard();
    let (obs, sample) = random_inputs(comp, 1);
    let steps = noise.timesteps(n_d)?;
    median_ms(1, iters, || {
        let cond = denoiser.encode(&obs, false)?;
        let process = if prepared {
            denoiser.prepare(&cond, &steps)?
        } else {
            vadf_api::prepare_plain(denoiser, &cond, &steps)?
        };
        let mut x = sample.shallow_clone();
        for (i, &k) in steps.iter().enumerate() {
            let out = process.predict(&x, i)?;
            let z = noise.needs_variance_noise().then(|| Tensor::randn_like(&x));
            x = noise.step(&out, k, &x, n_d, z.as_ref())?;
        }
        Ok(())
    })
}

/// Iteration counts of `vadf bench denoiser`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BenchIters {
    /// Timed forward passes per batch size (after 3 warm-up passes).
    pub forward: usize,
    /// Timed chunks per scheduler (after 1 warm-up chunk).
    pub chunk: usize,
}

impl Default for BenchIters {
    /// Meant to finish in about a minute; on the shared 2-core machine (load ~4)
    /// even `--iters 2 --chunk-iters 1` took over 200 s for Push-T DP-C (not yet tuned).
    fn default() -> Self {
        BenchIters {
            forward: 10,
            chunk: 3,
        }
    }
}

/// The result of `vadf bench denoiser`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DenoiserBench {
    /// Backbone plugin.
    pub backbone: String,
    /// Intra-op threads of both sides (tch's count, given to torch).
    pub threads: i32,
    /// The timed cases.
    pub timings: Vec<Timing>,
    /// The PyTorch side: its version and schedulers, or why it was skipped.
    pub torch: std::result::Result<String, String>,
}

impl DenoiserBench {
    /// The table: case, rust ms, torch ms, ratio.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<24} {:>10} {:>10} {:>8}\n",
            "case", "rust ms", "torch ms", "ratio"
        );
        for t in &self.timings {
            let (tm, r) = match (t.torch_ms, t.ratio()) {
                (Some(tm), Some(r)) => (format!("{tm:.2}"), format!("{r:.2}x")),
                _ => ("-".into(), "-".into()),
            };
            s.push_str(&format!(
                "{:<24} {:>10.2} {:>10} {:>8}\n",
                t.case, t.rust_ms, tm, r
            ));
        }
        s
    }
}

/// The `[noise]` table with its kind set to `kind` and the other kind's keys removed.
fn noise_table_as(comp: &Composition, kind: &str) -> toml::Table {
    let mut t = comp.config.noise.clone().unwrap_or_default();
    t.insert("kind".into(), toml::Value::String(kind.into()));
    let drop: &[&str] = if kind == "ddpm" {
        &["set_alpha_to_one", "eta"]
    } else {
        &["variance_type"]
    };
    for k in drop {
        t.remove(*k);
    }
    t
}

/// The chunk cases: (name, scheduler kind, n_d).
pub const CHUNK_CASES: [(&str, &str, usize); 2] = [
    ("chunk ddpm-100", "ddpm", 100),
    ("chunk ddim-10", "ddim", 10),
];

/// Forward batch sizes.
pub const FORWARD_BATCHES: [i64; 2] = [1, 56];
/// Batch sizes of the `encode` cases of an image policy.
pub const ENCODE_BATCHES: [i64; 2] = [1, 64];

/// The name of an `encode` case (frames = batch × n_obs_steps).
fn encode_case(b: i64, n_obs_steps: usize) -> String {
    format!("encode b={b} ({} frames)", b * n_obs_steps as i64)
}

/// Times the config's backbone (forward at batch 1 and 56, a DDPM-100 and a
/// DDIM-10 chunk at batch 1; with images also `encode` alone at batch 1 and
/// 64) and, for `dp-unet`, PyTorch eager on the same
/// weights through `python3 script` (default: the built-in copy of
/// `tools/bench_torch_denoiser.py`).
/// A missing python, torch or script only skips the comparison (the reason
/// is in [`DenoiserBench::torch`]).
pub fn bench_denoiser(
    comp: &Composition,
    iters: BenchIters,
    python: &std::path::Path,
    script: Option<&std::path::Path>,
) -> Result<DenoiserBench> {
    let table = comp.require("backbone", "`vadf bench denoiser`")?;
    let ctx = comp.context("backbone")?;
    let backbone = ctx.kind_of(table)?;
    let denoiser = comp.registry.build_denoiser(&ctx, table)?;
    let threads = tch::get_num_threads();
    let mut timings = Vec::new();
    for b in FORWARD_BATCHES {
        timings.push(Timing {
            case: format!("forward b={b}"),
            rust_ms: time_forward(comp, denoiser.as_ref(), b, iters.forward)?,
            torch_ms: None,
        });
    }
    let p = &comp.config.policy;
    if p.image_size.is_some() {
        for b in ENCODE_BATCHES {
            timings.push(Timing {
                case: encode_case(b, p.n_obs_steps),
                rust_ms: time_encode(comp, denoiser.as_ref(), b, iters.forward)?,
                torch_ms: None,
            });
        }
    }
    let mut noise_tables = Vec::new();
    for (case, kind, n_d) in CHUNK_CASES {
        let t = noise_table_as(comp, kind);
        let noise = comp
            .registry
            .build_noise_scheduler(&comp.context("noise")?, &t)?;
        for prepared in [true, false] {
            let d = denoiser.as_ref();
            timings.push(Timing {
                case: if prepared {
                    case.to_string()
                } else {
                    format!("{case} per step")
                },
                rust_ms: time_chunk(comp, d, noise.as_ref(), n_d, iters.chunk, prepared)?,
                torch_ms: None,
            });
        }
        noise_tables.push(t);
    }
    let torch = if backbone != "dp-unet" {
        Err(format!(
            "the PyTorch reference transcribes DP's ConditionalUnet1D only; backbone `{backbone}` has none"
        ))
    } else {
        let side = TorchSide {
            python,
            script,
            iters,
            threads,
        };
        torch_side_times(comp, denoiser.as_ref(), &noise_tables, &side).map(|(about, ms)| {
            for t in timings.iter_mut() {
                t.torch_ms = ms.get(&t.case).copied();
            }
            about
        })
    };
    Ok(DenoiserBench {
        backbone,
        threads,
        timings,
        torch,
    })
}

type TorchTimes = (String, std::collections::HashMap<String, f64>);

/// How to run the PyTorch side: the interpreter, the script (`None`: the
/// built-in one), the iteration counts and the intra-op threads.
struct TorchSide<'a> {
    python: &'a Path,
    script: Option<&'a Path>,
    iters: BenchIters,
    threads: i32,
}

/// Times PyTorch eager on the denoiser's weights: writes them and a spec
/// into a temporary folder, runs the script, and reads its milliseconds per
/// case. Any failure is the reason the comparison is skipped.
fn torch_side_times(
    comp: &Composition,
    denoiser: &dyn Denoiser,
    noise_tables: &[toml::Table],
    side: &TorchSide,
) -> std::result::Result<TorchTimes, String> {
    if let Some(s) = side.script.filter(|s| !s.is_file()) {
        return Err(format!("{} not found", s.display()));
    }
    let bbc = crate::cli::import::dp_unet_config(comp).map_err(|e| format!("[backbone]: {e}"))?;
    let dir = tempfile_dir().map_err(|e| format!("temp dir: {e}"))?;
    let run = || {
        let script = match side.script {
            Some(s) => s.to_path_buf(),
            None => {
                write_torch_scripts(&dir).map_err(|e| format!("writing the PyTorch side: {e}"))?
            }
        };
        let weights = dir.join("weights.safetensors");
        Tensor::write_safetensors(&sorted_variables(denoiser), &weights)
            .map_err(|e| format!("writing weights: {e}"))?;
        let spec = torch_spec(comp, &bbc, &weights, noise_tables, side);
        let spec_path = dir.join("spec.json");
        std::fs::write(&spec_path, spec.to_string()).map_err(|e| format!("writing spec: {e}"))?;
        let stdout = run_torch_side(side.python, &script, &spec_path)?;
        parse_torch_output(&stdout, &script)
    };
    let out = run();
    let _ = std::fs::remove_dir_all(&dir);
    out
}

/// The spec the PyTorch side reads: the weights, DP's `ConditionalUnet1D`
/// options, the shapes, the threads and the cases (chunk cases with their
/// `[noise]` tables).
fn torch_spec(
    comp: &Composition,
    bbc: &vadf_dp_unet::DpUnetConfig,
    weights: &Path,
    noise_tables: &[toml::Table],
    side: &TorchSide,
) -> serde_json::Value {
    let p = &comp.config.policy;
    let iters = side.iters;
    let forward: Vec<serde_json::Value> = FORWARD_BATCHES
        .iter()
        .map(|b| serde_json::json!({"case": format!("forward b={b}"), "batch": b, "iters": iters.forward, "warmup": 3}))
        .collect();
    let encode: Vec<serde_json::Value> = match &bbc.image_encoder {
        Some(_) => ENCODE_BATCHES
            .iter()
            .map(|b| serde_json::json!({"case": encode_case(*b, p.n_obs_steps), "batch": b, "iters": iters.forward, "warmup": 3}))
            .collect(),
        None => Vec::new(),
    };
    let image_encoder = bbc.image_encoder.as_ref().map(|e| {
        serde_json::json!({
            "config": e, "image_size": p.image_size, "state_first": e.state_first(),
            "feature_dim": e.feature_dim(),
        })
    });
    let chunks: Vec<serde_json::Value> = CHUNK_CASES
        .iter()
        .zip(noise_tables)
        .map(|((case, kind, n_d), t)| {
            serde_json::json!({"case": case, "scheduler": kind, "n_d": n_d, "iters": iters.chunk, "warmup": 1, "noise": t})
        })
        .collect();
    serde_json::json!({
        "weights": weights,
        "unet": {
            "input_dim": p.action_dim,
            "global_cond_dim": p.n_obs_steps as i64 * bbc.step_features(p).unwrap_or(p.state_dim as i64),
            "diffusion_step_embed_dim": bbc.diffusion_step_embed_dim,
            "down_dims": bbc.down_dims,
            "kernel_size": bbc.kernel_size,
            "n_groups": bbc.n_groups,
            "cond_predict_scale": bbc.cond_predict_scale,
        },
        "horizon": p.horizon, "action_dim": p.action_dim, "state_dim": p.state_dim,
        "n_obs_steps": p.n_obs_steps, "threads": side.threads,
        "forward": forward, "chunks": chunks, "encode": encode, "image_encoder": image_encoder,
    })
}

/// Runs `python script spec` and returns the script's stdout (a failed
/// run: its last stderr line).
pub(crate) fn run_torch_side(
    python: &Path,
    script: &Path,
    spec: &Path,
) -> std::result::Result<Vec<u8>, String> {
    let out = std::process::Command::new(python)
        .arg(script)
        .arg(spec)
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let last = err.lines().last().unwrap_or("").to_string();
        return Err(format!(
            "{} {} failed ({}): {last}",
            python.display(),
            script.display(),
            out.status
        ));
    }
    Ok(out.stdout)
}

/// The PyTorch side's output: milliseconds per case, and a line about it
/// (torch version, threads, schedulers).
fn parse_torch_output(stdout: &[u8], script: &Path) -> std::result::Result<TorchTimes, String> {
    let v: serde_json::Value = serde_json::from_slice(stdout)
        .map_err(|e| format!("unreadable output of {}: {e}", script.display()))?;
    let mut ms = std::collections::HashMap::new();
    for c in v["cases"].as_array().into_iter().flatten() {
        if let (Some(case), Some(t)) = (c["case"].as_str(), c["ms"].as_f64()) {
            ms.insert(case.to_string(), t);
        }
    }
    let about = format!(
        "PyTorch {} eager, {} threads, schedulers: {}",
        v["torch"].as_str().unwrap_or("?"),
        v["threads"],
        v["schedulers"].as_str().unwrap_or("?")
    );
    Ok((about, ms))
}

/// The PyTorch side, built in so an installed `vadf` needs no source tree.
const TORCH_SCRIPT: &str = include_str!("../../tools/bench_torch_denoiser.py");
/// The transcription of DP's `ConditionalUnet1D` the PyTorch side imports.
const DP_REFERENCE: &str = include_str!("../../tools/dp_reference.py");
/// The transcription of DP's and LeRobot's image encoders it imports.
const VISION_REFERENCE: &str = include_str!("../../tools/vision_reference.py");

/// Writes the built-in PyTorch side into `dir`; returns the script to run.
fn write_torch_scripts(dir: &std::path::Path) -> std::io::Result<std::path::PathBuf> {
    write_torch_script(dir, "bench_torch_denoiser.py", TORCH_SCRIPT)
}

/// Writes the PyTorch `script` (named `name`) into `dir` beside the reference
/// transcriptions it imports; returns its path.
pub(crate) fn write_torch_script(
    dir: &std::path::Path,
    name: &str,
    script: &str,
) -> std::io::Result<std::path::PathBuf> {
    std::fs::write(dir.join("dp_reference.py"), DP_REFERENCE)?;
    std::fs::write(dir.join("vision_reference.py"), VISION_REFERENCE)?;
    let path = dir.join(name);
    std::fs::write(&path, script)?;
    Ok(path)
}

/// A fresh temporary folder for one benchmark's PyTorch side (unique per
/// process and call: benchmarks may run side by side in one test binary).
pub(crate) fn tempfile_dir() -> std::io::Result<std::path::PathBuf> {
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let d = std::env::temp_dir().join(format!("vadf-bench-{}-{n}", std::process::id()));
    std::fs::create_dir_all(&d)?;
    Ok(d)
}
