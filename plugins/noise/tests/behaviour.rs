//! Error paths, purity in N_d, add_noise and the plugin registrations.

use tch::{Kind, Tensor};
use vadf_api::testing::fixtures;
use vadf_api::{BuildContext, NoiseScheduler, PredictionType, Registry, VadfError};
use vadf_noise::{BetaSchedule, Ddim, DdimConfig, Ddpm, DdpmConfig};

fn ddpm() -> Ddpm {
    Ddpm::new(DdpmConfig::default()).unwrap()
}

fn ddim() -> Ddim {
    Ddim::new(DdimConfig::default()).unwrap()
}

/// A fixed, seed-dependent `[2, 16, 2]` tensor, computed without torch's
/// global RNG (tests run in parallel threads).
fn x(seed: i64) -> Tensor {
    (Tensor::arange(64, (Kind::Float, tch::Device::Cpu)) * (0.37 + 0.11 * seed as f64)
        + seed as f64)
        .sin()
        .reshape([2, 16, 2])
        * 1.5
}

#[test]
fn step_count_out_of_range_is_an_error() {
    for s in [&ddpm() as &dyn NoiseScheduler, &ddim()] {
        for n in [0usize, 101] {
            let e = s.timesteps(n).unwrap_err().to_string();
            assert!(e.contains(&format!("n_denoise_steps = {n}")), "{e}");
            assert!(e.contains("1 ..= 100"), "{e}");
            let e = s.step(&x(0), 0, &x(1), n, Some(&x(2))).unwrap_err();
            assert!(e.to_string().contains("out of range"), "{e}");
        }
    }
}

#[test]
fn nan_model_output_is_named() {
    let mo = x(0);
    let _ = mo.get(0).get(3).get(1).fill_(f64::NAN);
    for s in [&ddpm() as &dyn NoiseScheduler, &ddim()] {
        let e = s.step(&mo, 90, &x(1), 10, Some(&x(2))).unwrap_err();
        assert!(e.to_string().contains("model_output contains NaN"), "{e}");
    }
    let sample = x(1);
    let _ = sample.get(1).fill_(f64::NAN);
    let e = ddim().step(&x(0), 90, &sample, 10, None).unwrap_err();
    assert!(e.to_string().contains("sample contains NaN"), "{e}");
}

#[test]
fn ddpm_needs_variance_noise_except_at_zero() {
    let s = ddpm();
    assert!(s.needs_variance_noise());
    let e = s.step(&x(0), 90, &x(1), 10, None).unwrap_err();
    assert!(e.to_string().contains("variance_noise"), "{e}");
    // the last step adds no noise, so none is needed
    assert!(s.step(&x(0), 0, &x(1), 10, None).is_ok());
    // ddim at eta = 0 is deterministic
    assert!(!ddim().needs_variance_noise());
    assert!(ddim().step(&x(0), 90, &x(1), 10, None).is_ok());
}

#[test]
fn ddpm_rejects_a_timestep_outside_the_process() {
    let s = ddpm();
    let e = s.step(&x(0), 95, &x(1), 10, Some(&x(2))).unwrap_err();
    assert!(
        e.to_string()
            .contains("not one of the 10-step DDPM timesteps"),
        "{e}"
    );
    let e = s.step(&x(0), 100, &x(1), 10, Some(&x(2))).unwrap_err();
    assert!(
        e.to_string().contains("outside the training timesteps"),
        "{e}"
    );
    assert_eq!(s.previous_timestep(90, 10).unwrap(), 80);
    assert_eq!(s.previous_timestep(0, 10).unwrap(), -1);
    assert_eq!(s.previous_timestep(72, 37).unwrap(), 70);
}

#[test]
fn shape_mismatch_names_the_tensor() {
    let bad = Tensor::zeros([2, 16, 3], (Kind::Float, tch::Device::Cpu));
    let e = ddim().step(&bad, 90, &x(1), 10, None).unwrap_err();
    match e {
        VadfError::Shape { tensor, .. } => assert_eq!(tensor, "model_output"),
        other => panic!("{other}"),
    }
    let e = ddpm().step(&x(0), 90, &x(1), 10, Some(&bad)).unwrap_err();
    assert!(e.to_string().contains("variance_noise"), "{e}");
}

#[test]
fn pure_in_n_d_interleaved_calls_agree() {
    // The same step gives the same result whatever was asked before.
    let s = ddim();
    let a = s.step(&x(0), 90, &x(1), 10, None).unwrap();
    let _ = s.step(&x(0), 72, &x(1), 37, None).unwrap();
    let _ = s.timesteps(3).unwrap();
    let b = s.step(&x(0), 90, &x(1), 10, None).unwrap();
    assert!(a.equal(&b));
    // and the step count matters: t = 90 goes to 80 with 10 steps, to 89 with 100
    let c = s.step(&x(0), 90, &x(1), 100, None).unwrap();
    assert!(!a.equal(&c));
}

#[test]
fn full_reverse_process_denoises_a_known_x0() {
    // With the exact ε of a fixed x₀ (|x₀| < 1), DDIM recovers x₀ from pure noise.
    let s = ddim();
    let x0 = x(3) / 1.5 * 0.8;
    let eps = x(4);
    let ac = s.alphas_cumprod()[99];
    let t_max = Tensor::from_slice(&[99i64, 99]);
    let mut xt = s.add_noise(&x0, &eps, &t_max).unwrap();
    assert!(
        ((&xt - (&x0 * ac.sqrt() + &eps * (1.0 - ac).sqrt()))
            .abs()
            .max())
        .double_value(&[])
            < 1e-6
    );
    for n_d in [10usize, 4, 1] {
        let ts = s.timesteps(n_d).unwrap();
        xt = s
            .add_noise(&x0, &eps, &Tensor::from_slice(&[ts[0], ts[0]]))
            .unwrap();
        for t in ts {
            let at = s.alphas_cumprod()[t as usize];
            // ε that is exact for x_t and x₀
            let e = (&xt - &x0 * at.sqrt()) / (1.0 - at).sqrt();
            xt = s.step(&e, t, &xt, n_d, None).unwrap();
        }
        let err = (&xt - &x0).abs().max().double_value(&[]);
        assert!(err < 1e-4, "n_d = {n_d}: |x - x0| = {err}");
    }
}

#[test]
fn add_noise_checks_inputs() {
    let s = ddpm();
    let e = s
        .add_noise(&x(0), &x(1), &Tensor::from_slice(&[0i64, 100]))
        .unwrap_err();
    assert!(e.to_string().contains("timestep 100"), "{e}");
    let e = s
        .add_noise(&x(0), &x(1), &Tensor::from_slice(&[0i64, 1, 2]))
        .unwrap_err();
    assert!(e.to_string().contains("timesteps"), "{e}");
    let e = s
        .add_noise(&x(0), &x(1), &Tensor::from_slice(&[0.5f32, 1.0]))
        .unwrap_err();
    assert!(e.to_string().contains("integer"), "{e}");
    // t = 0 on the linear schedule keeps almost all of x₀
    let lin = Ddpm::new(DdpmConfig {
        beta_schedule: BetaSchedule::Linear,
        ..Default::default()
    })
    .unwrap();
    let y = lin
        .add_noise(
            &x(0),
            &Tensor::zeros([2, 16, 2], (Kind::Float, tch::Device::Cpu)),
            &Tensor::from_slice(&[0i64, 0]),
        )
        .unwrap();
    let want = x(0) * (1.0f64 - 1e-4).sqrt();
    assert!((y - want).abs().max().double_value(&[]) < 1e-6);
}

fn ctx(reg: &Registry) -> BuildContext<'_> {
    fixtures::context(reg, fixtures::dims(20, 2, 16))
        .with_file("run.toml")
        .with_key("noise")
}

#[test]
fn plugins_build_from_toml() {
    let reg = Registry::with_builtins().unwrap();
    let c = ctx(&reg);
    let t: vadf_api::toml::Table = vadf_api::toml::from_str(
        r#"kind = "ddim"
           prediction_type = "sample"
           num_train_timesteps = 100"#,
    )
    .unwrap();
    let s = reg.build_noise_scheduler(&c, &t).unwrap();
    assert_eq!(s.prediction_type(), PredictionType::Sample);
    assert_eq!(s.timesteps(10).unwrap()[0], 90);
    let t: vadf_api::toml::Table = vadf_api::toml::from_str(r#"kind = "ddpm""#).unwrap();
    let s = reg.build_noise_scheduler(&c, &t).unwrap();
    assert_eq!(s.num_train_timesteps(), 100);
    assert!(
        (s.betas()[99] - 0.999).abs() < 1e-6,
        "default is squaredcos_cap_v2"
    );

    // unknown key, bad enum value and out-of-range values name the key
    for (toml, key) in [
        ("kind = \"ddpm\"\nbeta_shedule = \"linear\"", "beta_shedule"),
        (
            "kind = \"ddpm\"\nbeta_schedule = \"cosine\"",
            "beta_schedule",
        ),
        ("kind = \"ddim\"\neta = 2.0", "noise.eta"),
        ("kind = \"ddim\"\nsteps_offset = 100", "noise.steps_offset"),
        (
            "kind = \"ddpm\"\nnum_train_timesteps = 0",
            "noise.num_train_timesteps",
        ),
    ] {
        let t: vadf_api::toml::Table = vadf_api::toml::from_str(toml).unwrap();
        let e = reg
            .validate(&c, vadf_api::PluginKind::NoiseScheduler, &t)
            .unwrap_err()
            .to_string();
        assert!(e.contains("run.toml") && e.contains(key), "{toml}: {e}");
    }
}
