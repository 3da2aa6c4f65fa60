//! Parity with diffusers: reverse trajectories recorded by
//! `tools/make_parity_fixtures.py` from diffusers' DDPMScheduler /
//! DDIMScheduler, replayed step by step through `NoiseScheduler::step` with the
//! same model outputs and noise. Every intermediate sample must match within
//! 1e-5 (absolute, plus 1e-5 relative for the unclipped cases whose x₀ grows
//! large).
use std::collections::HashMap;
use std::path::PathBuf;

use tch::Tensor;
use vadf_api::NoiseScheduler;
use vadf_noise::{BetaSchedule, Ddim, DdimConfig, Ddpm, DdpmConfig, Schedule};

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/parity")
}

fn load() -> (HashMap<String, Tensor>, Vec<serde_json::Value>) {
    let t = Tensor::read_safetensors(fixture_dir().join("noise_schedulers.safetensors"))
        .expect("read fixture");
    let cases: Vec<serde_json::Value> = serde_json::from_str(
        &std::fs::read_to_string(fixture_dir().join("noise_schedulers.json")).unwrap(),
    )
    .unwrap();
    (t.into_iter().collect(), cases)
}

/// Largest `|a - b| / (1e-5 + 1e-5 |b|)`; <= 1 passes.
fn excess(a: &Tensor, b: &Tensor) -> f64 {
    let diff = (a - b).abs();
    let tol = b.abs() * 1e-5 + 1e-5;
    (diff / tol).max().double_value(&[])
}

#[test]
fn trajectories_match_diffusers() {
    let (t, cases) = load();
    assert!(cases.len() >= 48, "fixture has {} cases", cases.len());
    let mut worst = 0.0f64;
    let mut exact = 0usize;
    for case in &cases {
        let name = case["name"].as_str().unwrap();
        let n_d = case["n_denoise_steps"].as_u64().unwrap() as usize;
        let sched: Box<dyn NoiseScheduler> = match case["scheduler"].as_str().unwrap() {
            "ddpm" => Box::new(
                Ddpm::new(serde_json::from_value::<DdpmConfig>(case["config"].clone()).unwrap())
                    .unwrap(),
            ),
            "ddim" => Box::new(
                Ddim::new(serde_json::from_value::<DdimConfig>(case["config"].clone()).unwrap())
                    .unwrap(),
            ),
            other => panic!("unknown scheduler {other}"),
        };
        let want_ts = Vec::<i64>::try_from(&t[&format!("{name}.timesteps")]).unwrap();
        assert_eq!(sched.timesteps(n_d).unwrap(), want_ts, "{name}: timesteps");
        let mo = &t[&format!("{name}.model_outputs")];
        let noise = t.get(&format!("{name}.noise"));
        let samples = &t[&format!("{name}.samples")];
        let mut x = samples.get(0);
        for (i, &ts) in want_ts.iter().enumerate() {
            let vn = noise.map(|n| n.get(i as i64));
            x = sched
                .step(&mo.get(i as i64), ts, &x, n_d, vn.as_ref())
                .unwrap_or_else(|e| panic!("{name} step {i} (t = {ts}): {e}"));
            let want = samples.get(i as i64 + 1);
            let e = excess(&x, &want);
            if x.equal(&want) {
                exact += 1;
            } else if std::env::var("PARITY_DEBUG").is_ok() {
                eprintln!(
                    "{name} {} step {i} t={ts}: max abs diff {}",
                    case["config"],
                    (&x - &want).abs().max().double_value(&[])
                );
            }
            assert!(
                e <= 1.0,
                "{name} ({case}) step {i} t = {ts}: off by {e} tolerances\nours {x}\ndiffusers {want}"
            );
            worst = worst.max(e);
        }
    }
    eprintln!("worst step error: {worst} tolerances; bit-exact steps: {exact}");
}

#[test]
fn tables_match_diffusers() {
    let (t, _) = load();
    for (key, bs) in [
        ("linear", BetaSchedule::Linear),
        ("squaredcos_cap_v2", BetaSchedule::SquaredcosCapV2),
    ] {
        let s = Schedule::new(100, bs, 1e-4, 0.02).unwrap();
        let betas = Vec::<f32>::try_from(&t[&format!("table.{key}.betas")]).unwrap();
        let ac = Vec::<f32>::try_from(&t[&format!("table.{key}.alphas_cumprod")]).unwrap();
        assert_eq!(s.betas, betas, "{key} betas");
        assert_eq!(s.alphas_cumprod, ac, "{key} alphas_cumprod");
    }
}

#[test]
fn add_noise_matches_diffusers() {
    let (t, _) = load();
    for (key, bs) in [
        ("linear", BetaSchedule::Linear),
        ("squaredcos_cap_v2", BetaSchedule::SquaredcosCapV2),
    ] {
        let sched = Ddpm::new(DdpmConfig {
            beta_schedule: bs,
            ..Default::default()
        })
        .unwrap();
        let g = |n: &str| &t[&format!("add_noise.{key}.{n}")];
        let got = sched
            .add_noise(g("original"), g("noise"), g("timesteps"))
            .unwrap();
        assert!(excess(&got, g("expected")) <= 1.0, "{key} add_noise");
    }
}
