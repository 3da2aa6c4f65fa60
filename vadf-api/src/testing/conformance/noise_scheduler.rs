//! The [`NoiseScheduler`] suite: β and ᾱ tables of length K with
//! ᾱ = ∏(1 − β); `timesteps(n)` gives n descending values in `[0, K)` (for
//! small n; n = K may be refused) and refuses 0 and K + 1; `add_noise` is `sqrt(ᾱ) x₀ + sqrt(1 − ᾱ) ε` and
//! refuses mismatched shapes and out-of-range timesteps; a reverse process
//! of `step`s stays finite and shaped like the sample, is deterministic for
//! given noise, and refuses a missing variance noise, wrong shapes, NaN
//! model output and out-of-range timesteps.
use tch::{Device, Kind, Tensor};

use super::{or_panic, ConformanceFailure, Report};
use crate::testing::fixtures::tensor;
use crate::NoiseScheduler;

/// Checks `s`.
pub fn check(s: &dyn NoiseScheduler) -> std::result::Result<(), ConformanceFailure> {
    let mut r = Report::new("noise scheduler");
    if tables(&mut r, s) {
        timesteps(&mut r, s);
        add_noise(&mut r, s);
        reverse(&mut r, s);
    }
    r.finish()
}

/// [`check`], panicking with the failures.
pub fn assert_conforms(s: &dyn NoiseScheduler) {
    or_panic(check(s))
}

fn tables(r: &mut Report, s: &dyn NoiseScheduler) -> bool {
    let k = s.num_train_timesteps();
    let (betas, ac) = (s.betas(), s.alphas_cumprod());
    if !r.expect(k >= 1, || "num_train_timesteps is 0".into())
        || !r.expect(betas.len() == k && ac.len() == k, || {
            format!(
                "{} betas and {} alphas_cumprod for num_train_timesteps = {k}; both need one per timestep",
                betas.len(),
                ac.len()
            )
        })
    {
        return false;
    }
    if let Some((i, b)) = betas
        .iter()
        .enumerate()
        .find(|(_, b)| !(**b > 0.0 && **b < 1.0))
    {
        r.fail(format!("beta[{i}] = {b}; every β must lie in (0, 1)"));
        return false;
    }
    let mut prod = 1.0f64;
    for (i, (b, a)) in betas.iter().zip(ac).enumerate() {
        prod *= 1.0 - b;
        if (a - prod).abs() > 1e-3 * prod + 1e-6 {
            r.fail(format!(
                "alphas_cumprod[{i}] = {a}, but the product of (1 - β) up to {i} is {prod}"
            ));
            return false;
        }
    }
    true
}

/// Step counts the suite runs: 1, 2 and a few (deduplicated, ≤ K), which
/// must work, and K, which a configuration may refuse (e.g. a steps offset
/// pushing the first of K timesteps to K).
fn step_counts(k: usize) -> Vec<(usize, bool)> {
    let mut n = vec![1, 2, k.min(5)];
    n.retain(|&x| x <= k);
    n.sort_unstable();
    n.dedup();
    let mut out: Vec<(usize, bool)> = n.into_iter().map(|n| (n, true)).collect();
    if out.last().map(|x| x.0) != Some(k) {
        out.push((k, false));
    }
    out
}

fn timesteps(r: &mut Report, s: &dyn NoiseScheduler) {
    let k = s.num_train_timesteps();
    for (n, must) in step_counts(k) {
        let ts = if must {
            r.call(&format!("timesteps({n})"), || s.timesteps(n))
        } else {
            r.optional(&format!("timesteps({n})"), || s.timesteps(n))
        };
        let Some(ts) = ts else {
            continue;
        };
        r.expect(ts.len() == n, || {
            format!("timesteps({n}) returned {} values", ts.len())
        });
        r.expect(ts.windows(2).all(|w| w[1] < w[0]), || {
            format!("timesteps({n}) = {ts:?} is not strictly descending")
        });
        r.expect(ts.iter().all(|&t| t >= 0 && (t as usize) < k), || {
            format!("timesteps({n}) = {ts:?} leaves the training timesteps 0..{k}")
        });
    }
    r.rejects("timesteps(0)", || s.timesteps(0));
    r.rejects(&format!("timesteps({}) (K + 1)", k + 1), || {
        s.timesteps(k + 1)
    });
}

fn add_noise(r: &mut Report, s: &dyn NoiseScheduler) {
    let k = s.num_train_timesteps() as i64;
    let dev = Device::Cpu;
    let (x0, eps) = (tensor(&[2, 4, 3], 10, dev), tensor(&[2, 4, 3], 11, dev));
    let ts = [0i64, k - 1];
    let t = Tensor::from_slice(&ts);
    if let Some(y) = r.call("add_noise", || s.add_noise(&x0, &eps, &t)) {
        if r.expect(y.size() == x0.size(), || {
            format!(
                "add_noise returned {:?} for samples {:?}",
                y.size(),
                x0.size()
            )
        }) {
            let ac = s.alphas_cumprod();
            let want: Vec<Tensor> = ts
                .iter()
                .enumerate()
                .map(|(i, &t)| {
                    let a = ac[t as usize];
                    x0.get(i as i64) * a.sqrt() + eps.get(i as i64) * (1.0 - a).sqrt()
                })
                .collect();
            let err = (y.to_kind(Kind::Float) - Tensor::stack(&want, 0))
                .abs()
                .max()
                .double_value(&[]);
            r.expect(err < 1e-4, || {
                format!("add_noise differs from sqrt(ᾱ_t) x₀ + sqrt(1 - ᾱ_t) ε by {err}")
            });
        }
    }
    let other = tensor(&[2, 4, 2], 12, dev);
    r.rejects("add_noise with noise shaped unlike the samples", || {
        s.add_noise(&x0, &other, &t)
    });
    let t3 = Tensor::from_slice(&[0i64, 1, 2]);
    r.rejects("add_noise with 3 timesteps for 2 samples", || {
        s.add_noise(&x0, &eps, &t3)
    });
    for bad in [k, -1] {
        let tb = Tensor::from_slice(&[0i64, bad]);
        r.rejects(&format!("add_noise at timestep {bad}"), || {
            s.add_noise(&x0, &eps, &tb)
        });
    }
}

/// The variance noise `step` gets: `Some` when the scheduler needs it.
fn noise_for(s: &dyn NoiseScheduler, i: usize) -> Option<Tensor> {
    s.needs_variance_noise()
        .then(|| tensor(&[2, 4, 3], 100 + i as u64, Device::Cpu))
}

fn reverse(r: &mut Report, s: &dyn NoiseScheduler) {
    let k = s.num_train_timesteps();
    let n = k.min(5);
    let Some(ts) = r.call(&format!("timesteps({n})"), || s.timesteps(n)) else {
        return;
    };
    let run = |r: &mut Report| -> Option<Tensor> {
        let mut x = tensor(&[2, 4, 3], 20, Device::Cpu);
        for (i, &t) in ts.iter().enumerate() {
            let out = &x * 0.5;
            let v = noise_for(s, i);
            x = r.call(&format!("step at timestep {t} of {n}"), || {
                s.step(&out, t, &x, n, v.as_ref())
            })?;
        }
        Some(x)
    };
    let Some(x) = run(r) else { return };
    r.expect(x.size() == [2, 4, 3], || {
        format!(
            "a reverse process ended with shape {:?}, not the sample's [2, 4, 3]",
            x.size()
        )
    });
    r.expect(x.isfinite().all().int64_value(&[]) != 0, || {
        "a reverse process gave non-finite values".into()
    });
    if let Some(y) = run(r) {
        r.expect(y.equal(&x), || {
            "two reverse processes with the same inputs and noise differ".into()
        });
    }
    let t0 = ts[0];
    let x = tensor(&[2, 4, 3], 21, Device::Cpu);
    let out = tensor(&[2, 4, 3], 22, Device::Cpu);
    let v = noise_for(s, 0);
    if s.needs_variance_noise() && t0 > 0 {
        r.rejects(
            &format!("step at timestep {t0} without the variance noise it needs"),
            || s.step(&out, t0, &x, n, None),
        );
    }
    let wrong = tensor(&[2, 4, 2], 23, Device::Cpu);
    r.rejects("step with a model output shaped unlike the sample", || {
        s.step(&wrong, t0, &x, n, v.as_ref())
    });
    let nan = Tensor::full([2, 4, 3], f64::NAN, (Kind::Float, Device::Cpu));
    r.rejects("step with a NaN model output", || {
        s.step(&nan, t0, &x, n, v.as_ref())
    });
    r.rejects(&format!("step at timestep {k} (K)"), || {
        s.step(&out, k as i64, &x, n, v.as_ref())
    });
}
