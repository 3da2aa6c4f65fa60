//! "trailing" and "linspace" timestep spacing against diffusers 0.42.1
//! (fixtures by `tools/make_parity_fixtures.py spacing`):
//!
//! - the timestep lists for every N_d (K = 100) and some (K = 1000): equal to
//!   diffusers' wherever diffusers returns N_d values; where it returns
//!   N_d + 1 (its `arange` rounding; the extra value is `-1`) ours are its
//!   first N_d;
//! - reverse trajectories replayed step by step (DDPM: diffusers itself, with
//!   the cut list as custom timesteps where needed; DDIM: diffusers itself
//!   where the spacing is uniform, else diffusers' step arithmetic with the
//!   previous timestep set to the list's next, which is what vadf-noise does).
use std::collections::HashMap;
use std::path::PathBuf;

use tch::Tensor;
use vadf_api::NoiseScheduler;
use vadf_noise::{Ddim, DdimConfig, Ddpm, DdpmConfig, TimestepSpacing};

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/parity")
}

fn load() -> (HashMap<String, Tensor>, serde_json::Value) {
    let t = Tensor::read_safetensors(fixture_dir().join("noise_spacing.safetensors"))
        .expect("read fixture");
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture_dir().join("noise_spacing.json")).unwrap(),
    )
    .unwrap();
    (t.into_iter().collect(), meta)
}

fn excess(a: &Tensor, b: &Tensor) -> f64 {
    let diff = (a - b).abs();
    let tol = b.abs() * 1e-5 + 1e-5;
    (diff / tol).max().double_value(&[])
}

#[test]
fn timestep_lists_match_diffusers() {
    let (_, meta) = load();
    let lists = meta["timestep_lists"].as_array().unwrap();
    assert!(lists.len() >= 200);
    let mut cut = Vec::new();
    for l in lists {
        let k = l["k"].as_u64().unwrap() as usize;
        let n = l["n"].as_u64().unwrap() as usize;
        let spacing: TimestepSpacing = serde_json::from_value(l["spacing"].clone()).unwrap();
        let want: Vec<i64> = serde_json::from_value(l["diffusers"].clone()).unwrap();
        let ours = spacing.timesteps(k, n, 0).unwrap();
        assert_eq!(ours.len(), n, "{l}");
        if want.len() == n {
            assert_eq!(ours, want, "K = {k}, n = {n}, {spacing:?}");
        } else {
            assert_eq!(want.len(), n + 1, "{l}");
            assert_eq!(*want.last().unwrap(), -1, "{l}");
            assert_eq!(ours[..], want[..n], "K = {k}, n = {n}, {spacing:?}");
            cut.push((spacing, k, n));
        }
        // every list starts at K - 1 but linspace's single step, which is 0
        let first = if spacing == TimestepSpacing::Linspace && n == 1 {
            0
        } else {
            k as i64 - 1
        };
        assert_eq!(ours[0], first, "K = {k}, n = {n}, {spacing:?}");
    }
    // the diffusers defect this crate deviates from, pinned
    assert_eq!(
        cut,
        [29, 31, 58, 62, 97].map(|n| (TimestepSpacing::Trailing, 100, n))
    );
}

#[test]
fn spacing_trajectories_match_diffusers() {
    let (t, meta) = load();
    let cases = meta["trajectories"].as_array().unwrap();
    assert!(cases.len() >= 40, "fixture has {} cases", cases.len());
    let (mut exact, mut steps) = (0usize, 0usize);
    for case in cases {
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
            assert!(
                e <= 1.0,
                "{name} ({case}) step {i} t = {ts}: off by {e} tolerances\nours {x}\ndiffusers {want}"
            );
            exact += x.equal(&want) as usize;
            steps += 1;
        }
    }
    eprintln!("spacing trajectories: {exact} of {steps} steps bit-exact");
}

#[test]
fn ddim_trailing_steps_follow_the_list_and_end_at_alpha_one() {
    let s = Ddim::new(DdimConfig {
        timestep_spacing: TimestepSpacing::Trailing,
        ..Default::default()
    })
    .unwrap();
    let ts = s.timesteps(37).unwrap();
    assert_eq!(ts[0], 99);
    for w in ts.windows(2) {
        assert_eq!(s.previous_timestep(w[0], 37).unwrap(), w[1]);
    }
    assert_eq!(s.previous_timestep(*ts.last().unwrap(), 37).unwrap(), -1);
    // 98 is not a 37-step trailing timestep
    let e = s.previous_timestep(98, 37).unwrap_err().to_string();
    assert!(
        e.contains("not one of the 37-step DDIM timesteps (trailing"),
        "{e}"
    );
    // leading keeps diffusers' t - K // n_d for any t
    let lead = Ddim::new(DdimConfig::default()).unwrap();
    assert_eq!(lead.previous_timestep(71, 37).unwrap(), 69);
}

#[test]
fn ddpm_previous_timestep_follows_every_spacing() {
    for spacing in [
        TimestepSpacing::Leading,
        TimestepSpacing::Trailing,
        TimestepSpacing::Linspace,
    ] {
        let s = Ddpm::new(DdpmConfig {
            timestep_spacing: spacing,
            ..Default::default()
        })
        .unwrap();
        for n in [1usize, 3, 29, 37, 100] {
            let ts = s.timesteps(n).unwrap();
            assert_eq!(ts.len(), n);
            for (i, &t) in ts.iter().enumerate() {
                let want = ts.get(i + 1).copied().unwrap_or(-1);
                assert_eq!(
                    s.previous_timestep(t, n).unwrap(),
                    want,
                    "{spacing:?} n = {n}"
                );
            }
        }
    }
}

#[test]
fn spacing_parses_from_toml_and_rejects_offset_and_unknown_values() {
    let c: DdpmConfig = vadf_api::toml::from_str("timestep_spacing = \"trailing\"").unwrap();
    assert_eq!(c.timestep_spacing, TimestepSpacing::Trailing);
    assert!(vadf_api::toml::from_str::<DdimConfig>("timestep_spacing = \"sideways\"").is_err());
    let e = Ddim::new(DdimConfig {
        timestep_spacing: TimestepSpacing::Linspace,
        steps_offset: 1,
        ..Default::default()
    })
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("steps_offset = 1 only shifts \"leading\""),
        "{e}"
    );
    assert_eq!(
        Ddpm::new(DdpmConfig::default())
            .unwrap()
            .config()
            .timestep_spacing,
        TimestepSpacing::Leading
    );
}
