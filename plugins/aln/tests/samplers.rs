//! Behaviour of the ALN samplers on synthetic loss landscapes.
use rand::Rng as _;
use rand_distr_free::normal;
use vadf_aln::*;
use vadf_api::{rng::seeded, EpisodeSampler, TimestepSampler, TrainProgress};

mod rand_distr_free {
    /// Box–Muller standard normal (keeps the test free of extra crates).
    pub fn normal(rng: &mut vadf_api::rng::Rng) -> f32 {
        use rand::Rng as _;
        let u1: f64 = rng.random::<f64>().max(1e-12);
        let u2: f64 = rng.random();
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    }
}

const K: usize = 100;

/// Small ops on a shared 2-core machine: one intra-op thread is far faster.
fn one_thread() {
    tch::set_num_threads(1);
}
const BAND: std::ops::Range<usize> = 60..80;

/// Loss 5 inside the band, 1 outside, plus noise.
fn landscape(t: i64, rng: &mut vadf_api::rng::Rng) -> f32 {
    let base = if BAND.contains(&(t as usize)) {
        5.0
    } else {
        1.0
    };
    (base + 0.3 * normal(rng)).max(0.0)
}

fn band_mass(p: &[f32]) -> f32 {
    p[BAND].iter().sum()
}

/// `steps` batches of 64 with the loss `loss(t, step, rng)`.
fn train<S: TimestepSampler>(
    mut s: S,
    steps: usize,
    loss: impl Fn(i64, usize, &mut vadf_api::rng::Rng) -> f32,
) -> S {
    let mut rng = seeded(11);
    for step in 0..steps {
        let ts = s.sample(64, &mut rng).unwrap();
        let losses: Vec<f32> = ts.iter().map(|&t| loss(t, step, &mut rng)).collect();
        s.update(
            &ts,
            &losses,
            TrainProgress {
                step,
                total_steps: steps,
            },
        )
        .unwrap();
    }
    s
}

fn train_aln(params: AlnParams, steps: usize) -> AlnSampler {
    train(AlnSampler::new(params, 3).unwrap(), steps, |t, _, rng| {
        landscape(t, rng)
    })
}

fn params(lambda: f64, sign: RewardSign) -> AlnParams {
    AlnParams {
        num_train_timesteps: K,
        entropy_coef: lambda,
        warmup_steps: 20,
        reward_sign: sign,
        ..Default::default()
    }
}

#[test]
fn aln_moves_mass_to_the_high_loss_band_and_away_with_the_sign_flipped() {
    one_thread();
    let uniform = BAND.len() as f32 / K as f32;
    // paper default λ = 10: the optimum π ∝ exp(r̄/λ) is a mild tilt
    let hi = train_aln(params(10.0, RewardSign::HighLoss), 300);
    let m = band_mass(&hi.distribution());
    assert!(m > uniform * 1.08, "λ=10 high-loss band mass {m}");
    let lo = train_aln(params(10.0, RewardSign::LowLoss), 300);
    let m = band_mass(&lo.distribution());
    assert!(m < uniform / 1.08, "λ=10 low-loss band mass {m}");
    // a weaker entropy bonus gives a strong shift
    let hi = train_aln(params(1.0, RewardSign::HighLoss), 300);
    let m = band_mass(&hi.distribution());
    assert!(m > 0.5, "λ=1 high-loss band mass {m}");
    let lo = train_aln(params(1.0, RewardSign::LowLoss), 300);
    let m = band_mass(&lo.distribution());
    assert!(m < 0.08, "λ=1 low-loss band mass {m}");
    let p = lo.distribution();
    assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-4);
}

/// The band mass at the fixed point π ∝ exp(r̄(k)/λ) of [`landscape`]: with
/// band mass m the batch z-score of a band sample exceeds an outside one's
/// by 4/σ, σ² = 16·m(1 − m) + 0.3², so π_band/π_out = exp(4/(σλ)) per timestep.
fn fixed_point_band_mass(lambda: f64) -> f64 {
    let (n_in, n_out) = (BAND.len() as f64, (K - BAND.len()) as f64);
    let mut m = n_in / K as f64;
    for _ in 0..100 {
        let sd = (16.0 * m * (1.0 - m) + 0.09).sqrt();
        let ratio = (4.0 / (sd * lambda)).exp();
        m = n_in * ratio / (n_in * ratio + n_out);
    }
    m
}

#[test]
fn aln_mean_reaches_its_fixed_point_and_sum_is_mean_with_lambda_over_b() {
    one_thread();
    // mean at the paper's λ = 10: a mild tilt, at the predicted fixed point
    let mean = train_aln(params(10.0, RewardSign::HighLoss), 300);
    let m = band_mass(&mean.distribution()) as f64;
    let want = fixed_point_band_mass(10.0);
    assert!((want - 0.239).abs() < 0.002, "{want}");
    assert!(
        (m - want).abs() < 0.015,
        "λ=10 mean: band mass {m}, fixed point {want}"
    );
    // sum: B = 64 times the REINFORCE term, i.e. mean with λ/64: almost all mass on the band
    let sum = train_aln(
        AlnParams {
            reduction: Reduction::Sum,
            ..params(10.0, RewardSign::HighLoss)
        },
        300,
    );
    let m = band_mass(&sum.distribution());
    assert!(m > 0.95, "λ=10 sum: band mass {m}");
    let scaled = train_aln(params(10.0 / 64.0, RewardSign::HighLoss), 300);
    // (not bit-equal: the f32 rounding of 64× larger gradients and Adam's ε
    // differ, then the draws)
    let tv = sum
        .probs()
        .iter()
        .zip(scaled.probs())
        .map(|(a, b)| (a - b).abs())
        .sum::<f64>()
        / 2.0;
    assert!(tv < 0.03, "sum at λ and mean at λ/B: total variation {tv}");
    let m_scaled = band_mass(&scaled.distribution());
    assert!((m - m_scaled).abs() < 0.002, "band mass {m} vs {m_scaled}");
}

#[test]
fn aln_per_timestep_reward_ignores_a_stationary_hard_band_and_follows_a_rising_one() {
    one_thread();
    let p = AlnParams {
        reward: TimestepReward::PerTimestep,
        ..params(1.0, RewardSign::HighLoss)
    };
    // the band is hard but its loss stationary: r̄(k) ≈ 0, π stays uniform
    // (zscore at this λ puts > 0.5 on it, see the test above)
    let flat = train_aln(p.clone(), 300);
    let m = band_mass(&flat.distribution());
    assert!((m - 0.2).abs() < 0.02, "stationary band mass {m}");
    // a band whose loss rises stays above its running mean: mass moves there
    let rising = train(
        AlnSampler::new(p.clone(), 3).unwrap(),
        300,
        |t, step, rng| {
            let base = if BAND.contains(&(t as usize)) {
                1.0 + 0.01 * step as f32
            } else {
                1.0
            };
            (base + 0.3 * normal(rng)).max(0.0)
        },
    );
    let m = band_mass(&rising.distribution());
    assert!(m > 0.3, "rising band mass {m}");
    // the running statistics are part of the state: equal updates after a
    // restore give equal π (the restored sampler would reward 0 without them)
    let st = rising.save_state().unwrap();
    let mut b = AlnSampler::new(p.clone(), 7).unwrap();
    b.load_state(&st).unwrap();
    let mut a = rising;
    let (mut ra, mut rb, mut rl) = (seeded(5), seeded(5), seeded(6));
    for step in 300..310 {
        let ta = a.sample(64, &mut ra).unwrap();
        assert_eq!(ta, b.sample(64, &mut rb).unwrap());
        let l: Vec<f32> = ta
            .iter()
            .map(|&t| landscape(t, &mut rl) * (1 + t as usize % 3) as f32)
            .collect();
        let pr = TrainProgress {
            step,
            total_steps: 400,
        };
        a.update(&ta, &l, pr).unwrap();
        b.update(&ta, &l, pr).unwrap();
    }
    assert_eq!(a.distribution(), b.distribution());
    // a zscore checkpoint does not resume a per_timestep run
    let z = train_aln(params(1.0, RewardSign::HighLoss), 2)
        .save_state()
        .unwrap();
    let e = b.load_state(&z).unwrap_err().to_string();
    assert!(
        e.contains("reward") && e.contains("per_timestep") && e.contains("zscore"),
        "{e}"
    );
}

#[test]
fn kim_moves_mass_to_the_band_whose_loss_falls_not_to_the_high_loss_band() {
    one_thread();
    // band B (bins 2, 3) falls from 5 to 1 over 200 steps; band A (bins 6, 7)
    // stays at 5; the rest stays at 1
    let (a, b) = (60..80, 20..40);
    let kim = train(
        KimSampler::new(KimParams {
            entropy_coef: 1e-3,
            ..Default::default()
        })
        .unwrap(),
        200,
        |t, step, rng| {
            let t = t as usize;
            let base = if a.contains(&t) {
                5.0
            } else if b.contains(&t) {
                5.0 - 0.02 * step as f32
            } else {
                1.0
            };
            (base + 0.3 * normal(rng)).max(0.0)
        },
    );
    let p = kim.distribution();
    let (ma, mb) = (p[a].iter().sum::<f32>(), p[b].iter().sum::<f32>());
    assert!(
        mb > 0.6 && ma < 0.1,
        "falling band {mb}, high flat band {ma}"
    );
    let d = kim.decrease_rates();
    for (j, r) in d.iter().enumerate() {
        let want = if j == 2 || j == 3 { 0.02 } else { 0.0 };
        assert!(
            (r - want).abs() < 0.003,
            "band {j}: decrease {r} per step, want {want}"
        );
    }
    let st = kim.save_state().unwrap();
    let mut other = KimSampler::new(KimParams {
        bins: 5,
        ..Default::default()
    })
    .unwrap();
    let e = other.load_state(&st).unwrap_err().to_string();
    assert!(
        e.contains("bins") && e.contains('5') && e.contains("10"),
        "{e}"
    );
}

#[test]
fn min_snr_weights_are_the_closed_form_and_clamp_at_gamma() {
    use vadf_api::testing::fixtures;
    use vadf_api::Registry;
    let reg = Registry::with_builtins().unwrap();
    let ctx = fixtures::context(&reg, fixtures::dims(2, 2, 16));
    let build = |src: &str| {
        let t: toml::Table = src.parse().unwrap();
        reg.build_timestep_sampler(&ctx, &t).unwrap()
    };
    let linear = "kind = \"min-snr\"\nnum_train_timesteps = 50\nbeta_schedule = \"linear\"";
    let eps = build(linear);
    let x0 = build(&format!(
        "{linear}\ngamma = 2.0\nprediction_type = \"sample\""
    ));
    // SNR_k = ᾱ_k/(1 − ᾱ_k), ᾱ_k = Π_{j ≤ k} (1 − β_j), β linear from 1e-4 to 0.02
    let mut acp = 1.0;
    let snr: Vec<f64> = (0..50)
        .map(|k| {
            acp *= 1.0 - (1e-4 + (0.02 - 1e-4) * k as f64 / 49.0);
            acp / (1.0 - acp)
        })
        .collect();
    let ts: Vec<i64> = (0..50).collect();
    let (we, wx) = (eps.loss_weights(&ts), x0.loss_weights(&ts));
    for k in 0..50 {
        let (e, x) = (snr[k].min(5.0) / snr[k], snr[k].min(2.0));
        assert!(
            ((we[k] as f64) - e).abs() < 1e-6 * e,
            "ε k={k}: {} vs {e}",
            we[k]
        );
        assert!(
            ((wx[k] as f64) - x).abs() < 1e-6 * x,
            "x₀ k={k}: {} vs {x}",
            wx[k]
        );
    }
    // both sides of the clamp occur: SNR_0 ≈ 1e4, SNR_49 ≈ 1.5
    assert!(snr[0] > 5e3 && snr[49] < 2.0);
    assert!((we[0] as f64 - 5.0 / snr[0]).abs() < 1e-9 && we[49] == 1.0);
    assert!(wx[0] == 2.0 && (wx[49] as f64 - snr[49]).abs() < 1e-6);
    // timesteps stay uniform
    assert!(eps.distribution().iter().all(|&p| (p - 0.02).abs() < 1e-7));
}

#[test]
fn warmup_samples_uniformly_and_debias_weights_are_inverse_probabilities() {
    one_thread();
    let mut s = AlnSampler::new(
        AlnParams {
            num_train_timesteps: K,
            warmup_steps: 5,
            learn_during_warmup: false,
            debias: true,
            entropy_coef: 1.0,
            ..Default::default()
        },
        1,
    )
    .unwrap();
    let p0 = s.distribution();
    let mut rng = seeded(2);
    for step in 0..5 {
        let ts = s.sample(32, &mut rng).unwrap();
        assert!(
            s.loss_weights(&ts).iter().all(|&w| w == 1.0),
            "warm-up is unweighted"
        );
        let losses: Vec<f32> = ts.iter().map(|&t| landscape(t, &mut rng)).collect();
        s.update(
            &ts,
            &losses,
            TrainProgress {
                step,
                total_steps: 100,
            },
        )
        .unwrap();
    }
    assert_eq!(
        s.distribution(),
        p0,
        "no learning during warm-up when disabled"
    );
    for step in 5..60 {
        let ts = s.sample(64, &mut rng).unwrap();
        let losses: Vec<f32> = ts.iter().map(|&t| landscape(t, &mut rng)).collect();
        s.update(
            &ts,
            &losses,
            TrainProgress {
                step,
                total_steps: 100,
            },
        )
        .unwrap();
    }
    let p = s.probs().to_vec();
    let ts = s.sample(16, &mut rng).unwrap();
    for (t, w) in ts.iter().zip(s.loss_weights(&ts)) {
        let want = 1.0 / (K as f64 * p[*t as usize]);
        assert!(((w as f64) - want).abs() < 1e-4 * want, "{w} vs {want}");
    }
}

#[test]
fn aln_rejects_bad_feedback() {
    one_thread();
    let mut s = AlnSampler::new(params(10.0, RewardSign::HighLoss), 0).unwrap();
    let pr = TrainProgress {
        step: 0,
        total_steps: 10,
    };
    let e = s
        .update(&[0, 100], &[1.0, 1.0], pr)
        .unwrap_err()
        .to_string();
    assert!(e.contains("timestep 100") && e.contains("0..100"), "{e}");
    let e = s.update(&[0, 1], &[1.0], pr).unwrap_err().to_string();
    assert!(e.contains("2 samples but 1 losses"), "{e}");
    let e = s
        .update(&[0, 1], &[1.0, f32::NAN], pr)
        .unwrap_err()
        .to_string();
    assert!(e.contains("NaN"), "{e}");
}

#[test]
fn aln_state_round_trips_including_the_optimiser() {
    one_thread();
    let a = train_aln(params(1.0, RewardSign::HighLoss), 60);
    let st = a.save_state().unwrap();
    let mut b = AlnSampler::new(params(1.0, RewardSign::HighLoss), 999).unwrap();
    assert_ne!(a.distribution(), b.distribution());
    b.load_state(&st).unwrap();
    assert_eq!(a.distribution(), b.distribution());
    // the same feedback afterwards gives the same π: Adam moments and step were restored
    let mut a = a;
    let (mut ra, mut rb, mut rl) = (seeded(5), seeded(5), seeded(6));
    for step in 60..70 {
        let ta = a.sample(64, &mut ra).unwrap();
        let tb = b.sample(64, &mut rb).unwrap();
        assert_eq!(ta, tb);
        let l: Vec<f32> = ta.iter().map(|&t| landscape(t, &mut rl)).collect();
        let pr = TrainProgress {
            step,
            total_steps: 100,
        };
        a.update(&ta, &l, pr).unwrap();
        b.update(&tb, &l, pr).unwrap();
    }
    assert_eq!(a.distribution(), b.distribution());
    // a sampler of another shape refuses the state
    let mut c = AlnSampler::new(
        AlnParams {
            hidden: 32,
            ..params(1.0, RewardSign::HighLoss)
        },
        0,
    )
    .unwrap();
    let e = c.load_state(&st).unwrap_err().to_string();
    assert!(
        e.contains("hidden") && e.contains("32") && e.contains("256"),
        "{e}"
    );
    let mut u = UniformTimesteps::new(K);
    let e = u.load_state(&st).unwrap_err().to_string();
    assert!(e.contains("`aln`") && e.contains("`uniform`"), "{e}");
}

#[test]
fn importance_follows_q_star() {
    one_thread();
    let betas = schedule::betas(schedule::BetaSchedule::Linear, 50, 1e-4, 0.02);
    let mut s = ImportanceSampler::from_betas(&betas, true).unwrap();
    let q = s.distribution();
    let mut rng = seeded(4);
    let ts = s.sample(200_000, &mut rng).unwrap();
    let mut counts = vec![0usize; 50];
    for &t in &ts {
        counts[t as usize] += 1;
    }
    for k in [0usize, 25, 49] {
        let f = counts[k] as f32 / ts.len() as f32;
        assert!(
            (f - q[k]).abs() < 0.01 + 0.1 * q[k],
            "k={k}: {f} vs {}",
            q[k]
        );
    }
    let w = s.loss_weights(&[0, 49]);
    assert!((w[0] - 1.0 / (50.0 * q[0])).abs() < 1e-3 * w[0]);
    assert!(ImportanceSampler::from_betas(&[0.1, 1.5], false).is_err());
}

/// Episodes 0..5 are "noisy demos": their windows have high loss.
fn episode_loss(e: usize, rng: &mut vadf_api::rng::Rng) -> f32 {
    let base = if e < 5 { 3.0 } else { 1.0 };
    (base + 0.5 * normal(rng)).max(0.0)
}

#[test]
fn reweight_raises_noisy_episodes_above_clean_ones() {
    one_thread();
    let n = 20;
    let windows: Vec<usize> = (0..n).map(|i| 10 + i % 3).collect();
    let mut s = AlnReweight::new(AlnReweightParams::default());
    s.init(&windows).unwrap();
    let mut rng = seeded(8);
    let total = 300;
    for step in 0..total {
        let eps = s.sample(32, &mut rng).unwrap();
        let l: Vec<f32> = eps.iter().map(|&e| episode_loss(e, &mut rng)).collect();
        s.update(
            &eps,
            &vec![0; eps.len()],
            &l,
            TrainProgress {
                step,
                total_steps: total,
            },
        )
        .unwrap();
    }
    let w = s.weights();
    let noisy_min = w[..5].iter().cloned().fold(f32::INFINITY, f32::min);
    let clean_max = w[5..].iter().cloned().fold(0.0, f32::max);
    assert!(
        noisy_min > clean_max,
        "noisy {:?} clean {:?}",
        &w[..5],
        &w[5..]
    );
    assert!(
        (w.iter().sum::<f32>() / n as f32 - 1.0).abs() < 1e-4,
        "mean 1"
    );
    assert!(w.iter().all(|&x| x >= 1e-4_f32 * 0.99));
    // sampling follows the weights: noisy episodes now drawn more often than their window share
    let eps = s.sample(20_000, &mut rng).unwrap();
    let frac = eps.iter().filter(|&&e| e < 5).count() as f32 / eps.len() as f32;
    let share = windows[..5].iter().sum::<usize>() as f32 / windows.iter().sum::<usize>() as f32;
    assert!(
        frac > share * 1.3,
        "noisy fraction {frac} vs window share {share}"
    );
}

/// Mean weight of episodes 0..5 minus that of the rest, and whether every
/// one of 0..5 outweighs every other, after training with `reward` on a loss
/// f(k)·g(episode) whose timestep factor f spans 100× (f falls with k) and
/// whose hard episodes (0..5, g = 2) are hard only at the low-loss timesteps
/// k ≥ 50. The hard episodes draw k from `hard_ks` (the others from 0..100).
fn reweight_on_timestep_scaled_loss(
    reward: EpisodeReward,
    hard_ks: std::ops::Range<i64>,
) -> (f32, bool) {
    let n = 20;
    let mut s = AlnReweight::new(AlnReweightParams {
        reward,
        ..Default::default()
    });
    s.init(&vec![10; n]).unwrap();
    let mut rng = seeded(8);
    for step in 0..300 {
        let eps = s.sample(32, &mut rng).unwrap();
        let ts: Vec<i64> = eps
            .iter()
            .map(|&e| rng.random_range(if e < 5 { hard_ks.clone() } else { 0..100 }))
            .collect();
        let l: Vec<f32> = eps
            .iter()
            .zip(&ts)
            .map(|(&e, &k)| {
                let g = if e < 5 && k >= 50 { 2.0 } else { 1.0 };
                10f32.powf(-2.0 * k as f32 / 100.0) * g * (0.1 * normal(&mut rng)).exp()
            })
            .collect();
        s.update(
            &eps,
            &ts,
            &l,
            TrainProgress {
                step,
                total_steps: 300,
            },
        )
        .unwrap();
    }
    let w = s.weights();
    let hard_min = w[..5].iter().cloned().fold(f32::INFINITY, f32::min);
    let easy_max = w[5..].iter().cloned().fold(0.0, f32::max);
    let gap = w[..5].iter().sum::<f32>() / 5.0 - w[5..].iter().sum::<f32>() / 15.0;
    (gap, hard_min > easy_max)
}

#[test]
fn reweight_log_zscore_sees_hardness_at_low_loss_timesteps() {
    one_thread();
    let (z_gap, _) = reweight_on_timestep_scaled_loss(EpisodeReward::Zscore, 0..100);
    let (log_gap, separated) = reweight_on_timestep_scaled_loss(EpisodeReward::LogZscore, 0..100);
    assert!(
        separated,
        "log_zscore: a hard episode weighs less than an easy one"
    );
    assert!(
        log_gap > 1.5 * z_gap,
        "log_zscore gap {log_gap}, zscore gap {z_gap}"
    );
}

#[test]
fn reweight_per_timestep_ranks_episodes_by_hardness_not_by_the_timesteps_they_drew() {
    one_thread();
    // The hard episodes draw only the low-loss timesteps: their raw (and log)
    // losses are below the clean episodes', which also draw the high-loss ones.
    let (z_gap, _) = reweight_on_timestep_scaled_loss(EpisodeReward::Zscore, 50..100);
    let (log_gap, _) = reweight_on_timestep_scaled_loss(EpisodeReward::LogZscore, 50..100);
    assert!(
        z_gap < 0.0 && log_gap < 0.0,
        "zscore gap {z_gap}, log_zscore gap {log_gap}: expected both to rank the hard episodes lower"
    );
    for hard_ks in [50..100, 0..100] {
        let (gap, separated) =
            reweight_on_timestep_scaled_loss(EpisodeReward::PerTimestep, hard_ks.clone());
        assert!(
            separated && gap > 0.5,
            "per_timestep, hard episodes drawing {hard_ks:?}: gap {gap}, every hard one above every clean one: {separated}"
        );
    }
}

#[test]
fn reweight_per_timestep_state_round_trips_and_other_rewards_are_refused() {
    one_thread();
    let per_timestep = |k: usize| AlnReweightParams {
        reward: EpisodeReward::PerTimestep,
        num_train_timesteps: k,
        ..Default::default()
    };
    let build = |p: AlnReweightParams| {
        let mut s = AlnReweight::new(p);
        s.init(&[5, 6, 7]).unwrap();
        s
    };
    let batch = |rng: &mut vadf_api::rng::Rng| {
        let eps: Vec<usize> = (0..8).map(|_| rng.random_range(0..3)).collect();
        let ts: Vec<i64> = (0..8).map(|_| rng.random_range(0..4)).collect();
        let l: Vec<f32> = eps
            .iter()
            .zip(&ts)
            .map(|(&e, &k)| ((e + 1) * (k as usize + 1)) as f32 + rng.random::<f32>())
            .collect();
        (eps, ts, l)
    };
    let pr = |step| TrainProgress {
        step,
        total_steps: 40,
    };
    let mut a = build(per_timestep(4));
    let mut rng = seeded(4);
    for step in 0..20 {
        let (e, t, l) = batch(&mut rng);
        a.update(&e, &t, &l, pr(step)).unwrap();
    }
    let st = a.save_state().unwrap();
    let mut b = build(per_timestep(4));
    b.load_state(&st).unwrap();
    // equal updates give equal weights only if the statistics came back too
    for step in 20..25 {
        let (e, t, l) = batch(&mut rng);
        a.update(&e, &t, &l, pr(step)).unwrap();
        b.update(&e, &t, &l, pr(step)).unwrap();
    }
    assert_eq!(a.weights(), b.weights());
    let err = |s: &mut AlnReweight, st| s.load_state(st).unwrap_err().to_string();
    let e = err(&mut build(AlnReweightParams::default()), &st);
    assert!(
        e.contains("this run has zscore, the checkpoint per_timestep"),
        "{e}"
    );
    let zscore_state = build(AlnReweightParams::default()).save_state().unwrap();
    let e = err(&mut build(per_timestep(4)), &zscore_state);
    assert!(
        e.contains("this run has per_timestep, the checkpoint zscore"),
        "{e}"
    );
    let e = err(&mut build(per_timestep(5)), &st);
    assert!(e.contains("expected 5"), "{e}");
    let e = a.update(&[0], &[4], &[1.0], pr(0)).unwrap_err().to_string();
    assert!(e.contains("timestep 4 is outside 0..4"), "{e}");
}

#[test]
fn reweight_alpha_anneals_and_state_round_trips() {
    one_thread();
    let mut s = AlnReweight::new(AlnReweightParams {
        alpha_max: 0.2,
        alpha_min: 0.02,
        ..Default::default()
    });
    let a0 = s.alpha(TrainProgress {
        step: 0,
        total_steps: 100,
    });
    let a1 = s.alpha(TrainProgress {
        step: 50,
        total_steps: 100,
    });
    let a2 = s.alpha(TrainProgress {
        step: 100,
        total_steps: 100,
    });
    assert!((a0 - 0.2).abs() < 1e-12 && (a1 - 0.11).abs() < 1e-12 && (a2 - 0.02).abs() < 1e-12);
    s.init(&[5, 6, 7, 8]).unwrap();
    let mut rng = seeded(1);
    for step in 0..20 {
        let eps = s.sample(8, &mut rng).unwrap();
        let l: Vec<f32> = eps
            .iter()
            .map(|&e| e as f32 + rng.random::<f32>())
            .collect();
        s.update(
            &eps,
            &vec![0; eps.len()],
            &l,
            TrainProgress {
                step,
                total_steps: 100,
            },
        )
        .unwrap();
    }
    let st = s.save_state().unwrap();
    let mut t = AlnReweight::new(AlnReweightParams::default());
    t.init(&[5, 6, 7, 8]).unwrap();
    t.load_state(&st).unwrap();
    assert_eq!(s.weights(), t.weights());
    let (mut r1, mut r2) = (seeded(3), seeded(3));
    assert_eq!(
        s.sample(50, &mut r1).unwrap(),
        t.sample(50, &mut r2).unwrap()
    );
    let mut other = AlnReweight::new(AlnReweightParams::default());
    other.init(&[5, 6]).unwrap();
    let e = other.load_state(&st).unwrap_err().to_string();
    assert!(e.contains("2 episodes") && e.contains("Some(4)"), "{e}");
    let e = s
        .update(
            &[7],
            &[0],
            &[1.0],
            TrainProgress {
                step: 0,
                total_steps: 1,
            },
        )
        .unwrap_err();
    assert!(e.to_string().contains("episode 7 is outside 0..4"), "{e}");
}

#[test]
fn uniform_episodes_follow_window_counts() {
    one_thread();
    let mut s = UniformEpisodes::default();
    let mut rng = seeded(0);
    assert!(s
        .sample(1, &mut rng)
        .unwrap_err()
        .to_string()
        .contains("before init"));
    assert!(s.init(&[0, 0]).is_err());
    s.init(&[10, 30, 0]).unwrap();
    let eps = s.sample(40_000, &mut rng).unwrap();
    let f1 = eps.iter().filter(|&&e| e == 1).count() as f32 / eps.len() as f32;
    assert!((f1 - 0.75).abs() < 0.01, "{f1}");
    assert!(
        eps.iter().all(|&e| e != 2),
        "an episode without windows is never drawn"
    );
    assert_eq!(s.weights(), vec![0.25, 0.75, 0.0]);
}

#[test]
fn registry_builds_every_plugin_and_rejects_bad_keys() {
    one_thread();
    use vadf_api::testing::fixtures;
    use vadf_api::Registry;
    let reg = Registry::with_builtins().unwrap();
    let ctx = fixtures::context(&reg, fixtures::dims(2, 2, 16))
        .with_file("test.toml")
        .with_key("train.timestep_sampler");
    for src in [
        "kind = \"uniform\"",
        "kind = \"importance\"\nbeta_schedule = \"linear\"",
        "kind = \"aln\"\nreward_sign = \"low-loss\"\ndebias = true",
        "kind = \"aln\"\nreduction = \"sum\"\nreward = \"per_timestep\"\nreward_momentum = 0.9",
        "kind = \"min-snr\"\ngamma = 1\nprediction_type = \"sample\"",
        "kind = \"kim\"\nbins = 100",
    ] {
        let t: toml::Table = src.parse().unwrap();
        let s = reg.build_timestep_sampler(&ctx, &t).unwrap();
        assert_eq!(s.distribution().len(), 100);
    }
    for src in [
        "kind = \"uniform\"",
        "kind = \"aln-reweight\"\nalpha_max = 0.3",
        "kind = \"aln-reweight\"\nreward = \"log_zscore\"",
    ] {
        let t: toml::Table = src.parse().unwrap();
        reg.build_episode_sampler(&ctx, &t).unwrap();
    }
    let ts_error = |src: &str| {
        let t: toml::Table = src.parse().unwrap();
        reg.build_timestep_sampler(&ctx, &t)
            .err()
            .unwrap()
            .to_string()
    };
    for (src, words) in [
        (
            "kind = \"aln\"\nreward = \"x\"",
            &["test.toml", "reward", "per_timestep"][..],
        ),
        (
            "kind = \"aln\"\nreduction = \"avg\"",
            &["reduction", "mean", "sum"],
        ),
        (
            "kind = \"aln\"\nreward_momentum = 1.0",
            &["reward_momentum", "(0, 1)"],
        ),
        (
            "kind = \"min-snr\"\ndebias = true",
            &["unknown field", "debias"],
        ),
        ("kind = \"min-snr\"\ngamma = -1", &["gamma", "out of range"]),
        (
            "kind = \"importance\"\ngamma = 5",
            &["unknown field", "gamma"],
        ),
        ("kind = \"kim\"\nbins = 101", &["bins", "1 ..= 100"]),
    ] {
        let e = ts_error(src);
        assert!(words.iter().all(|w| e.contains(w)), "{src}: {e}");
    }
    let t: toml::Table = "kind = \"importance\"\nnum_train_timesteps = 3\nbetas = [0.1]"
        .parse()
        .unwrap();
    let e = reg
        .build_timestep_sampler(&ctx, &t)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("betas") && e.contains("1 values"), "{e}");
    let t: toml::Table = "kind = \"aln-reweight\"\nalpha_min = 0.5".parse().unwrap();
    let e = reg
        .build_episode_sampler(&ctx, &t)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("alpha_min"), "{e}");
}
