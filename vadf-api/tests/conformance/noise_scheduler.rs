//! A deterministic DDIM over 10 linear β, correct and with one flaw at a time.
use vadf_api::tch::{Kind, Tensor};
use vadf_api::testing::conformance::noise_scheduler::check;
use vadf_api::{NoiseScheduler, PredictionType, Result, VadfError};

#[derive(Clone, Copy, PartialEq)]
enum Flaw {
    AscendingTimesteps,
    ShortBetas,
    NotACumprod,
    WrongNoiseFormula,
    AcceptsNan,
    NeedsNoiseButIgnoresIt,
    RandomStep,
}

struct Ddim {
    betas: Vec<f64>,
    ac: Vec<f64>,
    flaw: Option<Flaw>,
}

const K: usize = 10;

fn ddim(flaw: Option<Flaw>) -> Ddim {
    let betas: Vec<f64> = (0..K).map(|i| 0.01 + 0.04 * i as f64).collect();
    let ac = match flaw {
        Some(Flaw::NotACumprod) => betas.iter().map(|b| 1.0 - b).collect(),
        _ => betas
            .iter()
            .scan(1.0, |p, b| {
                *p *= 1.0 - b;
                Some(*p)
            })
            .collect(),
    };
    Ddim { betas, ac, flaw }
}

impl Ddim {
    fn has(&self, f: Flaw) -> bool {
        self.flaw == Some(f)
    }

    fn check_t(&self, t: i64) -> Result<()> {
        if t < 0 || t as usize >= K {
            return Err(VadfError::invalid(
                "timestep",
                format!("{t} is outside 0..{K}"),
            ));
        }
        Ok(())
    }
}

fn same_shape(what: &str, t: &Tensor, like: &Tensor) -> Result<()> {
    if t.size() != like.size() {
        return Err(VadfError::shape(
            what,
            format!("{:?}", like.size()),
            format!("{:?}", t.size()),
        ));
    }
    Ok(())
}

impl NoiseScheduler for Ddim {
    fn num_train_timesteps(&self) -> usize {
        K
    }

    fn prediction_type(&self) -> PredictionType {
        PredictionType::Epsilon
    }

    fn betas(&self) -> &[f64] {
        if self.has(Flaw::ShortBetas) {
            &self.betas[1..]
        } else {
            &self.betas
        }
    }

    fn alphas_cumprod(&self) -> &[f64] {
        &self.ac
    }

    fn add_noise(&self, x0: &Tensor, noise: &Tensor, timesteps: &Tensor) -> Result<Tensor> {
        same_shape("noise", noise, x0)?;
        let ts: Vec<i64> = Vec::try_from(timesteps)?;
        if ts.len() as i64 != x0.size()[0] {
            return Err(VadfError::shape(
                "timesteps",
                "one per sample",
                format!("{}", ts.len()),
            ));
        }
        let rows: Result<Vec<Tensor>> = ts
            .iter()
            .enumerate()
            .map(|(i, &t)| {
                self.check_t(t)?;
                let a = self.ac[t as usize];
                let s = if self.has(Flaw::WrongNoiseFormula) {
                    (1.0 - a).sqrt()
                } else {
                    a.sqrt()
                };
                Ok(x0.get(i as i64) * s + noise.get(i as i64) * (1.0 - a).sqrt())
            })
            .collect();
        Ok(Tensor::stack(&rows?, 0))
    }

    fn timesteps(&self, n: usize) -> Result<Vec<i64>> {
        if n == 0 || n > K {
            return Err(VadfError::invalid(
                "n_denoise_steps",
                format!("{n}; valid: 1 ..= {K}"),
            ));
        }
        let mut ts: Vec<i64> = (0..n as i64).rev().map(|i| i * (K / n) as i64).collect();
        if self.has(Flaw::AscendingTimesteps) {
            ts.reverse();
        }
        Ok(ts)
    }

    fn step(
        &self,
        eps: &Tensor,
        t: i64,
        x: &Tensor,
        n: usize,
        variance_noise: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.check_t(t)?;
        same_shape("model_output", eps, x)?;
        if !self.has(Flaw::AcceptsNan) && eps.isnan().any().int64_value(&[]) != 0 {
            return Err(VadfError::invalid("model_output", "NaN"));
        }
        if let Some(v) = variance_noise {
            same_shape("variance_noise", v, x)?;
        }
        let a = self.ac[t as usize];
        let prev = t - (K / n) as i64;
        let ap = if prev >= 0 {
            self.ac[prev as usize]
        } else {
            1.0
        };
        let x0 = (x - eps * (1.0 - a).sqrt()) / a.sqrt();
        let out = x0 * ap.sqrt() + eps * (1.0 - ap).sqrt();
        Ok(if self.has(Flaw::RandomStep) {
            out + Tensor::randn(x.size(), (Kind::Float, x.device())) * 0.01
        } else {
            out
        })
    }

    fn needs_variance_noise(&self) -> bool {
        self.has(Flaw::NeedsNoiseButIgnoresIt)
    }
}

suite_cases! {
    |f| check(&ddim(f));
    // ascending timesteps fail
    Flaw::AscendingTimesteps => "not strictly descending",
    // a short beta table fails
    Flaw::ShortBetas => "one per timestep",
    // alphas cumprod that is no cumprod fails
    Flaw::NotACumprod => "the product of (1 - β)",
    // a wrong forward process fails
    Flaw::WrongNoiseFormula => "add_noise differs",
    // accepting nan model output fails
    Flaw::AcceptsNan => "NaN model output was accepted",
    // stepping without required noise fails
    Flaw::NeedsNoiseButIgnoresIt => "without the variance noise it needs was accepted",
    // a step drawing its own noise fails
    Flaw::RandomStep => "two reverse processes",
}
