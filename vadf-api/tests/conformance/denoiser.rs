//! A linear denoiser, correct and with one flaw at a time.
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

use vadf_api::guard::Guarded;
use vadf_api::tch::nn::{self, Module, VarStore};
use vadf_api::tch::{Device, Kind, Tensor};
use vadf_api::testing::conformance::denoiser::check;
use vadf_api::testing::fixtures::{dims, tensor};
use vadf_api::{Denoiser, ObsBatch, PolicyDims, PreparedDenoiser, Result, VadfError};

use crate::fails_with;

#[derive(Clone, Copy, PartialEq)]
enum Flaw {
    FlatOutput,
    Unseeded,
    NoShapeChecks,
    EvalDropout,
    StaysInTrainMode,
    NoGradInTrain,
    StalePrepare,
}

struct Linear {
    vs: VarStore,
    lin: nn::Linear,
    dims: PolicyDims,
    flaw: Option<Flaw>,
    train_mode: Cell<bool>,
}

static BUILDS: AtomicU64 = AtomicU64::new(0);

fn linear(dims: &PolicyDims, flaw: Option<Flaw>) -> Linear {
    let (s, a) = (
        (dims.n_obs_steps * dims.state_dim) as i64,
        (dims.horizon * dims.action_dim) as i64,
    );
    let vs = VarStore::new(Device::Cpu);
    let lin = nn::linear(vs.root() / "lin", a + s + 1, a, Default::default());
    let seed = match flaw {
        Some(Flaw::Unseeded) => BUILDS.fetch_add(1, Ordering::Relaxed) + 100,
        _ => 7,
    };
    let mut vars: Vec<_> = vs.variables().into_iter().collect();
    vars.sort_by(|x, y| x.0.cmp(&y.0));
    vadf_api::tch::no_grad(|| {
        for (i, (_, mut v)) in vars.into_iter().enumerate() {
            v.copy_(&(tensor(&v.size(), seed + i as u64, Device::Cpu) * 0.1));
        }
    });
    Linear {
        vs,
        lin,
        dims: dims.clone(),
        flaw,
        train_mode: Cell::new(false),
    }
}

impl Linear {
    fn has(&self, f: Flaw) -> bool {
        self.flaw == Some(f)
    }

    fn check_shape(&self, what: &str, t: &Tensor, want: &[i64]) -> Result<()> {
        if self.has(Flaw::NoShapeChecks) || t.size() == want {
            return Ok(());
        }
        Err(VadfError::shape(
            what,
            format!("{want:?}"),
            format!("{:?}", t.size()),
        ))
    }
}

impl Denoiser for Linear {
    fn var_store(&self) -> &VarStore {
        &self.vs
    }

    fn var_store_mut(&mut self) -> &mut VarStore {
        &mut self.vs
    }

    fn encode(&self, obs: &ObsBatch, _train: bool) -> Result<Tensor> {
        let b = obs.state.size().first().copied().unwrap_or(0);
        let d = &self.dims;
        self.check_shape(
            "obs.state",
            &obs.state,
            &[b, d.n_obs_steps as i64, d.state_dim as i64],
        )?;
        Ok(obs.state.flatten(1, -1))
    }

    fn predict(&self, sample: &Tensor, t: &Tensor, cond: &Tensor, train: bool) -> Result<Tensor> {
        let d = &self.dims;
        let (h, a) = (d.horizon as i64, d.action_dim as i64);
        let b = sample.size().first().copied().unwrap_or(0);
        self.check_shape("sample", sample, &[b, h, a])?;
        self.check_shape("timesteps", t, &[b])?;
        self.check_shape("cond", cond, &[b, (d.n_obs_steps * d.state_dim) as i64])?;
        if train {
            self.train_mode.set(true);
        } else if !self.has(Flaw::StaysInTrainMode) {
            self.train_mode.set(false);
        }
        let x = Tensor::cat(
            &[
                sample.flatten(1, -1),
                cond.shallow_clone(),
                t.to_kind(Kind::Float).unsqueeze(1),
            ],
            1,
        );
        let dropout = self.train_mode.get() || self.has(Flaw::EvalDropout);
        let x = x.dropout(0.5, dropout);
        let y = if train && self.has(Flaw::NoGradInTrain) {
            vadf_api::tch::no_grad(|| self.lin.forward(&x))
        } else {
            self.lin.forward(&x)
        };
        Ok(if self.has(Flaw::FlatOutput) {
            y
        } else {
            y.view([b, h, a])
        })
    }

    fn prepare(&self, cond: &Tensor, timesteps: &[i64]) -> Result<Box<dyn PreparedDenoiser + '_>> {
        if self.has(Flaw::StalePrepare) {
            // every step at the first step's timestep
            let first = vec![timesteps[0]; timesteps.len()];
            return vadf_api::prepare_plain(self, cond, &first);
        }
        vadf_api::prepare_plain(self, cond, timesteps)
    }
}

fn run(
    flaw: Option<Flaw>,
) -> std::result::Result<(), vadf_api::testing::conformance::ConformanceFailure> {
    let d = dims(3, 2, 4);
    check(&d, || Ok(Box::new(linear(&d, flaw)) as Box<dyn Denoiser>))
}

suite_cases! {
    |f| run(f);
    // a flattened output fails
    Flaw::FlatOutput => "shaped like the sample",
    // unseeded weights fail
    Flaw::Unseeded => "seed must fix the initial weights",
    // unchecked shapes fail as panics
    Flaw::NoShapeChecks => "panicked",
    // dropout in eval mode fails
    Flaw::EvalDropout => "eval mode gave two different results",
    // a mode left on after training fails
    Flaw::StaysInTrainMode => "a train-mode call changed eval-mode results",
    // a train mode without gradients fails
    Flaw::NoGradInTrain => "without a gradient graph",
    // a prepared process that ignores the step's timestep fails
    Flaw::StalePrepare => "prepared process at step 1 (timestep 3) differs from predict",
}

#[test]
fn a_guard_is_no_substitute_for_shape_checks() {
    let d = dims(3, 2, 4);
    let r = check(&d, || {
        Ok(Box::new(Guarded::<dyn Denoiser>::new(
            "linear".into(),
            Box::new(linear(&d, Some(Flaw::NoShapeChecks))),
        )) as Box<dyn Denoiser>)
    });
    fails_with(r, "caught by a guard");
}
