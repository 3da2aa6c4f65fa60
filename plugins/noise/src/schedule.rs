//! The β schedule, ᾱ, timestep spacing and the checks both schedulers share.
//!
//! Every quantity is computed in `f32` exactly as diffusers computes it
//! (`torch.linspace` / the Glide cosine list cast to float32, `1 - β`,
//! `torch.cumprod`), through libtorch itself where torch's kernel decides
//! the rounding, so the tables match diffusers bit for bit.
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::NoiseError;

/// How β is spread over the K training timesteps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum BetaSchedule {
    /// `torch.linspace(beta_start, beta_end, K)`.
    #[serde(rename = "linear")]
    Linear,
    /// Glide's cosine schedule (`betas_for_alpha_bar`, max β 0.999); Diffusion Policy's default.
    #[default]
    #[serde(rename = "squaredcos_cap_v2")]
    SquaredcosCapV2,
}

/// β, α and ᾱ per training timestep.
#[derive(Debug, Clone)]
pub struct Schedule {
    /// β per timestep, float32 values.
    pub betas: Vec<f32>,
    /// α = 1 − β.
    pub alphas: Vec<f32>,
    /// ᾱ = ∏ α.
    pub alphas_cumprod: Vec<f32>,
    betas_f64: Vec<f64>,
    alphas_cumprod_f64: Vec<f64>,
}

/// diffusers' `betas_for_alpha_bar` with the cosine transform (before the float32 cast).
fn cosine_betas(k: usize) -> Vec<f64> {
    let alpha_bar = |t: f64| {
        ((t + 0.008) / 1.008 * std::f64::consts::PI / 2.0)
            .cos()
            .powi(2)
    };
    (0..k)
        .map(|i| {
            let t1 = i as f64 / k as f64;
            let t2 = (i + 1) as f64 / k as f64;
            (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999)
        })
        .collect()
}

impl Schedule {
    /// Builds the tables of a `k`-step schedule.
    pub fn new(
        k: usize,
        beta_schedule: BetaSchedule,
        beta_start: f64,
        beta_end: f64,
    ) -> Result<Self, NoiseError> {
        if k == 0 {
            return Err(NoiseError::Config {
                key: "num_train_timesteps",
                message: "must be at least 1".into(),
            });
        }
        let opts = (Kind::Float, Device::Cpu);
        let betas = match beta_schedule {
            BetaSchedule::Linear => {
                if !(beta_start > 0.0 && beta_end < 1.0 && beta_start <= beta_end) {
                    return Err(NoiseError::Config {
                        key: "beta_start",
                        message: format!(
                            "need 0 < beta_start <= beta_end < 1; found beta_start = {beta_start}, \
                             beta_end = {beta_end}"
                        ),
                    });
                }
                Tensor::f_linspace(beta_start, beta_end, k as i64, opts)?
            }
            BetaSchedule::SquaredcosCapV2 => {
                let b: Vec<f32> = cosine_betas(k).into_iter().map(|b| b as f32).collect();
                Tensor::from_slice(&b)
            }
        };
        // `1.0 - betas` and `torch.cumprod(alphas, dim=0)`, through libtorch.
        let alphas = betas.f_neg()?.f_add_scalar(1.0)?;
        let alphas_cumprod = alphas.f_cumprod(0, Kind::Float)?;
        let to_vec = |t: &Tensor| -> Result<Vec<f32>, NoiseError> { Ok(Vec::<f32>::try_from(t)?) };
        let betas = to_vec(&betas)?;
        let alphas = to_vec(&alphas)?;
        let alphas_cumprod = to_vec(&alphas_cumprod)?;
        Ok(Schedule {
            betas_f64: betas.iter().map(|&b| b as f64).collect(),
            alphas_cumprod_f64: alphas_cumprod.iter().map(|&a| a as f64).collect(),
            betas,
            alphas,
            alphas_cumprod,
        })
    }

    /// K.
    pub fn len(&self) -> usize {
        self.betas.len()
    }

    /// Whether the schedule has no timesteps (never, once built).
    pub fn is_empty(&self) -> bool {
        self.betas.is_empty()
    }

    /// β as f64 (exact copies of the f32 values).
    pub fn betas_f64(&self) -> &[f64] {
        &self.betas_f64
    }

    /// ᾱ as f64 (exact copies of the f32 values).
    pub fn alphas_cumprod_f64(&self) -> &[f64] {
        &self.alphas_cumprod_f64
    }

    /// ᾱ at a timestep already checked to lie in `[0, K)`.
    pub(crate) fn ac(&self, t: i64) -> f32 {
        self.alphas_cumprod[t as usize]
    }

    /// Checks `0 <= t < K`.
    pub(crate) fn check_timestep(&self, t: i64) -> Result<(), NoiseError> {
        if t < 0 || t as usize >= self.len() {
            return Err(NoiseError::Timestep {
                timestep: t,
                message: format!(
                    "outside the training timesteps 0 ..= {}",
                    self.len() as i64 - 1
                ),
            });
        }
        Ok(())
    }

    /// diffusers' `add_noise`: `sqrt(ᾱ_t) x₀ + sqrt(1 − ᾱ_t) ε` per sample.
    pub fn add_noise(
        &self,
        original: &Tensor,
        noise: &Tensor,
        timesteps: &Tensor,
    ) -> Result<Tensor, NoiseError> {
        let shape = original.size();
        if shape.is_empty() {
            return Err(NoiseError::Shape {
                tensor: "original_samples",
                expected: "[B, ...] with at least one dimension".into(),
                found: format!("{shape:?}"),
            });
        }
        check_float("original_samples", original)?;
        if noise.size() != shape {
            return Err(NoiseError::Shape {
                tensor: "noise",
                expected: format!("{shape:?} (like original_samples)"),
                found: format!("{:?}", noise.size()),
            });
        }
        check_float("noise", noise)?;
        if timesteps.size() != [shape[0]] {
            return Err(NoiseError::Shape {
                tensor: "timesteps",
                expected: format!("[{}] (one per sample)", shape[0]),
                found: format!("{:?}", timesteps.size()),
            });
        }
        if !matches!(
            timesteps.kind(),
            Kind::Int64 | Kind::Int | Kind::Int16 | Kind::Uint8
        ) {
            return Err(NoiseError::Shape {
                tensor: "timesteps",
                expected: "an integer tensor (int64)".into(),
                found: format!("{:?}", timesteps.kind()),
            });
        }
        if shape[0] > 0 {
            let lo = timesteps.f_min()?.f_int64_value(&[])?;
            let hi = timesteps.f_max()?.f_int64_value(&[])?;
            self.check_timestep(lo)?;
            self.check_timestep(hi)?;
        }
        let device = original.device();
        let ac = Tensor::from_slice(&self.alphas_cumprod)
            .f_to_device(device)?
            .f_to_kind(original.kind())?;
        let at = ac.f_index_select(0, &timesteps.f_to_device(device)?.f_to_kind(Kind::Int64)?)?;
        let mut view = vec![shape[0]];
        view.extend(std::iter::repeat_n(1, shape.len() - 1));
        let sqrt_a = at.f_pow_tensor_scalar(0.5)?.f_view(view.as_slice())?;
        let sqrt_1ma = at
            .f_neg()?
            .f_add_scalar(1.0)?
            .f_pow_tensor_scalar(0.5)?
            .f_view(view.as_slice())?;
        Ok(sqrt_a
            .f_mul(original)?
            .f_add(&sqrt_1ma.f_mul(&noise.f_to_device(device)?)?)?)
    }
}

/// `x ** 0.5` of a float32 0-d tensor, through libtorch: diffusers raises its
/// 0-d ᾱ tensors to 0.5, and libtorch's one-element `pow` kernel rounds
/// differently from `f32::sqrt` in about one case in five; going through the
/// same kernel keeps every step bit-identical to diffusers.
pub(crate) fn pow_half(x: f32) -> Result<f32, NoiseError> {
    pow_f32(x, 0.5)
}

/// `x ** e` of a float32 0-d tensor, through libtorch (see [`pow_half`]).
pub(crate) fn pow_f32(x: f32, e: f64) -> Result<f32, NoiseError> {
    Ok(Tensor::from(x)
        .f_pow_tensor_scalar(e)?
        .f_double_value(&[])? as f32)
}

/// How the N_d inference timesteps are spread over `[0, K)`, as diffusers'
/// `timestep_spacing` (Table 2 of Lin et al. 2023, "Common Diffusion Noise
/// Schedules and Sample Steps are Flawed").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TimestepSpacing {
    /// `arange(0, N_d) * (K // N_d)`, reversed, `+ steps_offset`: starts at
    /// `(N_d - 1) * (K // N_d)`, which is far below `K - 1` when N_d does not
    /// divide K (N_d = 37, K = 100 starts at 72). Diffusion Policy's and
    /// diffusers' default.
    #[default]
    Leading,
    /// `round(arange(K, 0, -K / N_d)) - 1`: always starts at `K - 1`. Exactly
    /// N_d values (diffusers 0.42.1 returns N_d + 1, the last one `-1`, for
    /// some N_d through float rounding in `arange`, e.g. K = 100 and
    /// N_d ∈ {29, 31, 58, 62, 97}; those are cut to the first N_d).
    Trailing,
    /// `round(linspace(0, K - 1, N_d))`, reversed: starts at `K - 1`, ends at 0.
    Linspace,
}

impl TimestepSpacing {
    /// The name used in configs.
    pub fn as_str(self) -> &'static str {
        match self {
            TimestepSpacing::Leading => "leading",
            TimestepSpacing::Trailing => "trailing",
            TimestepSpacing::Linspace => "linspace",
        }
    }

    /// The N_d descending inference timesteps of a `k`-step schedule.
    ///
    /// `steps_offset` shifts leading spacing only; with the other spacings
    /// it must be 0 (diffusers silently ignores it there).
    pub fn timesteps(
        self,
        k: usize,
        n_denoise_steps: usize,
        steps_offset: usize,
    ) -> Result<Vec<i64>, NoiseError> {
        check_step_count(k, n_denoise_steps)?;
        match self {
            TimestepSpacing::Leading => leading_timesteps(k, n_denoise_steps, steps_offset),
            TimestepSpacing::Trailing | TimestepSpacing::Linspace if steps_offset != 0 => {
                Err(offset_needs_leading(self, steps_offset))
            }
            TimestepSpacing::Trailing => Ok(trailing_timesteps(k, n_denoise_steps)),
            TimestepSpacing::Linspace => Ok(linspace_timesteps(k, n_denoise_steps)),
        }
    }
}

/// The error for `steps_offset > 0` with a spacing other than leading.
pub(crate) fn offset_needs_leading(spacing: TimestepSpacing, steps_offset: usize) -> NoiseError {
    NoiseError::Config {
        key: "steps_offset",
        message: format!(
            "steps_offset = {steps_offset} only shifts \"leading\" timestep spacing; with \"{}\" \
             spacing (which diffusers computes without it) set steps_offset = 0",
            spacing.as_str()
        ),
    }
}

/// diffusers' "leading" spacing: `arange(0, n) * (K // n)`, reversed, plus the offset.
fn leading_timesteps(
    k: usize,
    n_denoise_steps: usize,
    steps_offset: usize,
) -> Result<Vec<i64>, NoiseError> {
    let ratio = (k / n_denoise_steps) as i64;
    let ts: Vec<i64> = (0..n_denoise_steps as i64)
        .rev()
        .map(|i| i * ratio + steps_offset as i64)
        .collect();
    if ts[0] as usize >= k {
        return Err(NoiseError::Config {
            key: "steps_offset",
            message: format!(
                "steps_offset = {steps_offset} pushes the first of {n_denoise_steps} timesteps to {} \
                 >= num_train_timesteps = {k}; lower steps_offset",
                ts[0]
            ),
        });
    }
    Ok(ts)
}

/// diffusers' "trailing" spacing, `np.round(np.arange(K, 0, -K / n)) - 1`,
/// cut to its first `n` values. numpy's `arange` fills element `i >= 2` as
/// `start + i * delta` with `delta = (start + step) - start`; that is
/// reproduced exactly, rounding half to even as `np.round` does.
fn trailing_timesteps(k: usize, n: usize) -> Vec<i64> {
    let start = k as f64;
    let step = -(k as f64 / n as f64);
    let second = start + step;
    let delta = second - start;
    (0..n)
        .map(|i| {
            let v = match i {
                0 => start,
                1 => second,
                _ => start + i as f64 * delta,
            };
            v.round_ties_even() as i64 - 1
        })
        .collect()
}

/// diffusers' "linspace" spacing, `np.linspace(0, K - 1, n).round()[::-1]`:
/// numpy computes `i * ((K - 1) / (n - 1))` and sets the last value to `K - 1`.
fn linspace_timesteps(k: usize, n: usize) -> Vec<i64> {
    let stop = (k - 1) as f64;
    let mut ts: Vec<i64> = if n == 1 {
        vec![0]
    } else {
        let step = stop / (n - 1) as f64;
        (0..n)
            .map(|i| {
                let v = if i == n - 1 { stop } else { i as f64 * step };
                v.round_ties_even() as i64
            })
            .collect()
    };
    ts.reverse();
    ts
}

/// The timestep after `t` in `timesteps` (`-1` after the last), or an error
/// when `t` is not one of them.
pub(crate) fn next_in_list(
    timesteps: &[i64],
    t: i64,
    what: &str,
    spacing: TimestepSpacing,
) -> Result<i64, NoiseError> {
    match timesteps.iter().position(|&s| s == t) {
        Some(i) => Ok(timesteps.get(i + 1).copied().unwrap_or(-1)),
        None => Err(NoiseError::Timestep {
            timestep: t,
            message: format!(
                "not one of the {}-step {what} timesteps ({} spacing: {}); use the values \
                 `timesteps({})` returns",
                timesteps.len(),
                spacing.as_str(),
                abbreviate(timesteps),
                timesteps.len()
            ),
        }),
    }
}

fn abbreviate(ts: &[i64]) -> String {
    if ts.len() <= 6 {
        format!("{ts:?}")
    } else {
        format!(
            "[{}, {}, {}, ..., {}]",
            ts[0],
            ts[1],
            ts[2],
            ts[ts.len() - 1]
        )
    }
}

/// `1 <= n_d <= K`.
pub(crate) fn check_step_count(k: usize, n_denoise_steps: usize) -> Result<(), NoiseError> {
    if n_denoise_steps == 0 || n_denoise_steps > k {
        return Err(NoiseError::StepCount {
            n_denoise_steps,
            num_train_timesteps: k,
        });
    }
    Ok(())
}

fn check_float(name: &'static str, t: &Tensor) -> Result<(), NoiseError> {
    if !matches!(
        t.kind(),
        Kind::Float | Kind::Double | Kind::Half | Kind::BFloat16
    ) {
        return Err(NoiseError::Shape {
            tensor: name,
            expected: "a floating-point tensor".into(),
            found: format!("{:?}", t.kind()),
        });
    }
    Ok(())
}

/// Shape, kind, device and NaN checks of a `step` call's tensors.
pub(crate) fn check_step_inputs(
    model_output: &Tensor,
    timestep: i64,
    sample: &Tensor,
    variance_noise: Option<&Tensor>,
) -> Result<(), NoiseError> {
    check_float("sample", sample)?;
    check_float("model_output", model_output)?;
    let shape = sample.size();
    let same = |name: &'static str, t: &Tensor| -> Result<(), NoiseError> {
        if t.size() != shape {
            return Err(NoiseError::Shape {
                tensor: name,
                expected: format!("{shape:?} (like sample)"),
                found: format!("{:?}", t.size()),
            });
        }
        if t.device() != sample.device() {
            return Err(NoiseError::Shape {
                tensor: name,
                expected: format!("on {:?} (like sample)", sample.device()),
                found: format!("on {:?}", t.device()),
            });
        }
        Ok(())
    };
    same("model_output", model_output)?;
    if let Some(v) = variance_noise {
        same("variance_noise", v)?;
        check_float("variance_noise", v)?;
    }
    let has_nan = |t: &Tensor| -> Result<bool, NoiseError> {
        Ok(t.f_isnan()?.f_any()?.f_int64_value(&[])? != 0)
    };
    if has_nan(model_output)? {
        return Err(NoiseError::NaN {
            tensor: "model_output",
            timestep,
        });
    }
    if has_nan(sample)? {
        return Err(NoiseError::NaN {
            tensor: "sample",
            timestep,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leading_spacing_matches_diffusers() {
        assert_eq!(
            leading_timesteps(100, 10, 0).unwrap(),
            vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
        );
        // 100 // 37 = 2: 72, 70, ..., 0
        let t = leading_timesteps(100, 37, 0).unwrap();
        assert_eq!(t.len(), 37);
        assert_eq!((t[0], t[36]), (72, 0));
        assert_eq!(leading_timesteps(100, 1, 0).unwrap(), vec![0]);
        assert_eq!(leading_timesteps(100, 4, 1).unwrap(), vec![76, 51, 26, 1]);
        assert!(matches!(
            TimestepSpacing::Leading.timesteps(100, 0, 0),
            Err(NoiseError::StepCount { .. })
        ));
        assert!(matches!(
            TimestepSpacing::Leading.timesteps(100, 101, 0),
            Err(NoiseError::StepCount { .. })
        ));
        assert!(matches!(
            leading_timesteps(100, 100, 1),
            Err(NoiseError::Config { .. })
        ));
    }

    #[test]
    fn trailing_spacing_starts_at_k_minus_one_with_exactly_n_distinct_steps() {
        assert_eq!(
            TimestepSpacing::Trailing.timesteps(100, 10, 0).unwrap(),
            vec![99, 89, 79, 69, 59, 49, 39, 29, 19, 9]
        );
        assert_eq!(
            TimestepSpacing::Trailing.timesteps(100, 1, 0).unwrap(),
            vec![99]
        );
        assert_eq!(
            TimestepSpacing::Trailing.timesteps(100, 3, 0).unwrap(),
            vec![99, 66, 32]
        );
        // diffusers 0.42.1 returns n + 1 values, the last -1, for these
        for k in [10usize, 100, 1000] {
            for n in 1..=k {
                let t = TimestepSpacing::Trailing.timesteps(k, n, 0).unwrap();
                assert_eq!(t.len(), n, "K = {k}, n = {n}");
                assert_eq!(t[0], k as i64 - 1, "K = {k}, n = {n}");
                assert!(t.windows(2).all(|w| w[1] < w[0]), "K = {k}, n = {n}: {t:?}");
                assert!(*t.last().unwrap() >= 0, "K = {k}, n = {n}: {t:?}");
            }
        }
        assert_eq!(
            TimestepSpacing::Trailing
                .timesteps(100, 29, 0)
                .unwrap()
                .len(),
            29
        );
    }

    #[test]
    fn linspace_spacing_spans_zero_to_k_minus_one() {
        assert_eq!(
            TimestepSpacing::Linspace.timesteps(100, 4, 0).unwrap(),
            vec![99, 66, 33, 0]
        );
        assert_eq!(
            TimestepSpacing::Linspace.timesteps(100, 1, 0).unwrap(),
            vec![0]
        );
        for n in 2..=100 {
            let t = TimestepSpacing::Linspace.timesteps(100, n, 0).unwrap();
            assert_eq!((t.len(), t[0], t[n - 1]), (n, 99, 0), "n = {n}");
            assert!(t.windows(2).all(|w| w[1] < w[0]), "n = {n}: {t:?}");
        }
    }

    #[test]
    fn steps_offset_needs_leading_spacing() {
        for s in [TimestepSpacing::Trailing, TimestepSpacing::Linspace] {
            let e = s.timesteps(100, 10, 1).unwrap_err().to_string();
            assert!(e.contains("steps_offset = 1 only shifts"), "{e}");
            assert!(s.timesteps(100, 0, 0).is_err());
            assert!(s.timesteps(100, 101, 0).is_err());
        }
    }

    #[test]
    fn cosine_schedule_caps_beta() {
        let s = Schedule::new(100, BetaSchedule::SquaredcosCapV2, 1e-4, 0.02).unwrap();
        assert_eq!(s.len(), 100);
        assert!((s.betas[99] - 0.999).abs() < 1e-6);
        assert!(s.betas.iter().all(|&b| b > 0.0 && b <= 0.999));
        // ᾱ decreases strictly
        assert!(s.alphas_cumprod.windows(2).all(|w| w[1] < w[0]));
    }

    #[test]
    fn linear_schedule_endpoints() {
        let s = Schedule::new(100, BetaSchedule::Linear, 1e-4, 0.02).unwrap();
        assert_eq!(s.betas[0], 1e-4f32);
        assert_eq!(s.betas[99], 0.02f32);
        assert!(Schedule::new(100, BetaSchedule::Linear, 0.5, 0.1).is_err());
        assert!(Schedule::new(0, BetaSchedule::Linear, 1e-4, 0.02).is_err());
    }
}
