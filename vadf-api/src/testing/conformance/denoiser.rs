//! The [`Denoiser`] suite: two builds from one context have the same
//! weights; `encode` keeps the batch; `predict` returns a finite float
//! tensor shaped like the sample; eval mode is deterministic and is not
//! changed by a train-mode call; train mode back-propagates into the
//! variables; a prepared reverse process (`prepare`) predicts what `predict`
//! does at each of its steps; wrong shapes are errors.
use tch::{Kind, Tensor};

use super::{or_panic, ConformanceFailure, Report};
use crate::testing::fixtures::{obs_batch, tensor};
use crate::{Denoiser, ObsBatch, PolicyDims, Result};

/// Checks the denoisers `build` makes for a policy of `dims` (the dims of
/// the context `build` uses). `build` is called twice.
pub fn check(
    dims: &PolicyDims,
    build: impl Fn() -> Result<Box<dyn Denoiser>>,
) -> std::result::Result<(), ConformanceFailure> {
    let mut r = Report::new("denoiser");
    if let (Some(a), Some(b)) = (r.call("build", &build), r.call("second build", &build)) {
        same_weights(&mut r, a.as_ref(), b.as_ref());
        behaviour(&mut r, dims, a.as_ref());
    }
    r.finish()
}

/// [`check`], panicking with the failures.
pub fn assert_conforms(dims: &PolicyDims, build: impl Fn() -> Result<Box<dyn Denoiser>>) {
    or_panic(check(dims, build))
}

fn same_weights(r: &mut Report, a: &dyn Denoiser, b: &dyn Denoiser) {
    let (va, vb) = (a.var_store().variables(), b.var_store().variables());
    if !r.expect(!a.var_store().trainable_variables().is_empty(), || {
        "the var store has no trainable variables: an optimiser would train nothing".into()
    }) {
        return;
    }
    let mut names: Vec<&String> = va.keys().collect();
    names.sort();
    let mut keys_b: Vec<&String> = vb.keys().collect();
    keys_b.sort();
    if !r.expect(names == keys_b, || {
        "two builds from the same context have different variables".into()
    }) {
        return;
    }
    if let Some(n) = names.into_iter().find(|n| !va[*n].equal(&vb[*n])) {
        r.fail(format!(
            "two builds from the same context differ in variable `{n}`: the context's seed must fix the initial weights"
        ));
    }
}

fn behaviour(r: &mut Report, dims: &PolicyDims, d: &dyn Denoiser) {
    let dev = d.var_store().device();
    let (b, h, a) = (2i64, dims.horizon as i64, dims.action_dim as i64);
    let obs = obs_batch(dims, 2, dev, 1);
    let sample = tensor(&[b, h, a], 2, dev);
    let t = Tensor::from_slice(&[3i64, 1]).to_device(dev);

    let eval = |r: &mut Report, what: &str| -> Option<Tensor> {
        tch::no_grad(|| {
            let cond = r.call(&format!("encode (eval){what}"), || d.encode(&obs, false))?;
            r.call(&format!("predict (eval){what}"), || {
                d.predict(&sample, &t, &cond, false)
            })
        })
    };
    let Some(cond) = r.call("encode (eval)", || tch::no_grad(|| d.encode(&obs, false))) else {
        return;
    };
    r.expect(cond.size().first() == Some(&b), || {
        format!(
            "encode of a batch of {b} returned {:?}: the batch must stay the first dimension",
            cond.size()
        )
    });
    if let Some(again) = r.call("encode (eval, again)", || {
        tch::no_grad(|| d.encode(&obs, false))
    }) {
        r.expect(again.equal(&cond), || {
            "encode in eval mode gave two different results for the same batch".into()
        });
    }
    let Some(y) = eval(r, "") else { return };
    check_output(r, "predict (eval)", &y, &sample);
    if let Some(y2) = eval(r, ", again") {
        r.expect(y2.equal(&y), || {
            "predict in eval mode gave two different results for the same input".into()
        });
    }
    prepared(r, d, &cond, &sample);
    train_step(r, d, &obs, &sample, &t);
    if let Some(y3) = eval(r, ", after a train-mode call") {
        r.expect(y3.equal(&y), || {
            "a train-mode call changed eval-mode results (a mode left on, e.g. dropout)".into()
        });
    }
    bad_inputs(r, dims, d, &obs, &cond, &sample, &t);
}

/// `prepare(cond, steps).predict(x, i)` against `predict(x, steps[i], cond)`.
fn prepared(r: &mut Report, d: &dyn Denoiser, cond: &Tensor, sample: &Tensor) {
    let steps = [7i64, 3, 0];
    let b = sample.size()[0];
    tch::no_grad(|| {
        let Some(p) = r.call("prepare", || d.prepare(cond, &steps)) else {
            return;
        };
        for (i, &t) in steps.iter().enumerate() {
            let tt = Tensor::full([b], t, (Kind::Int64, sample.device()));
            let (Some(want), Some(got)) = (
                r.call("predict (eval)", || d.predict(sample, &tt, cond, false)),
                r.call(&format!("prepared predict at step {i}"), || {
                    p.predict(sample, i)
                }),
            ) else {
                return;
            };
            check_output(r, "prepared predict", &got, sample);
            if got.size() != want.size() {
                return;
            }
            let diff = (&got - &want).abs().max().double_value(&[]);
            let scale = want.abs().max().double_value(&[]).max(1.0);
            r.expect(diff <= 1e-5 * scale, || {
                format!(
                    "the prepared process at step {i} (timestep {t}) differs from predict by {diff:e}"
                )
            });
        }
        r.rejects("prepared predict at a step past the prepared ones", || {
            p.predict(sample, steps.len())
        });
        let x3 = Tensor::cat(&[sample, &sample.narrow(0, 0, 1)], 0);
        r.rejects("prepared predict of a sample of another batch", || {
            p.predict(&x3, 0)
        });
    });
}

fn check_output(r: &mut Report, what: &str, y: &Tensor, sample: &Tensor) {
    r.expect(y.size() == sample.size(), || {
        format!(
            "{what} returned {:?}; it must be shaped like the sample {:?}",
            y.size(),
            sample.size()
        )
    });
    r.expect(y.kind() == Kind::Float, || {
        format!(
            "{what} returned {:?}; it must be float like the sample",
            y.kind()
        )
    });
    r.expect(y.isfinite().all().int64_value(&[]) != 0, || {
        format!("{what} returned non-finite values for finite input")
    });
}

fn train_step(r: &mut Report, d: &dyn Denoiser, obs: &ObsBatch, sample: &Tensor, t: &Tensor) {
    let Some(cond) = r.call("encode (train)", || d.encode(obs, true)) else {
        return;
    };
    let Some(y) = r.call("predict (train)", || d.predict(sample, t, &cond, true)) else {
        return;
    };
    check_output(r, "predict (train)", &y, sample);
    if !r.expect(y.requires_grad(), || {
        "predict in train mode returned a tensor without a gradient graph".into()
    }) {
        return;
    }
    let vars = d.var_store().trainable_variables();
    if r.call("backward of a train-mode loss", || {
        Ok(y.square().mean(Kind::Float).f_backward()?)
    })
    .is_some()
    {
        r.expect(
            vars.iter().any(|v| {
                let g = v.grad();
                g.defined() && g.abs().sum(Kind::Float).double_value(&[]) > 0.0
            }),
            || "a train-mode loss gave no variable a gradient".into(),
        );
    }
    for v in &vars {
        let mut g = v.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
}

fn bad_inputs(
    r: &mut Report,
    dims: &PolicyDims,
    d: &dyn Denoiser,
    obs: &ObsBatch,
    cond: &Tensor,
    sample: &Tensor,
    t: &Tensor,
) {
    let dev = sample.device();
    let (to, s) = (dims.n_obs_steps as i64, dims.state_dim as i64);
    let (h, a) = (dims.horizon as i64, dims.action_dim as i64);
    let with_state = |state: Tensor| ObsBatch {
        state,
        image: obs.image.as_ref().map(|x| x.shallow_clone()),
        points: obs.points.as_ref().map(|x| x.shallow_clone()),
    };
    tch::no_grad(|| {
        let o = with_state(tensor(&[2, to, s + 1], 3, dev));
        r.rejects("encode of a state with state_dim + 1 values", || {
            d.encode(&o, false)
        });
        let o = with_state(tensor(&[2, s], 3, dev));
        r.rejects("encode of a state without the n_obs_steps axis", || {
            d.encode(&o, false)
        });
        let x = tensor(&[2, h, a + 1], 4, dev);
        r.rejects("predict of a sample with action_dim + 1", || {
            d.predict(&x, t, cond, false)
        });
        let x = tensor(&[2, h + 1, a], 4, dev);
        r.rejects("predict of a sample with horizon + 1", || {
            d.predict(&x, t, cond, false)
        });
        let t3 = Tensor::from_slice(&[1i64, 2, 3]).to_device(dev);
        r.rejects("predict with 3 timesteps for a batch of 2", || {
            d.predict(sample, &t3, cond, false)
        });
        let obs3 = obs_batch(dims, 3, dev, 5);
        if let Some(cond3) = r.call("encode of a batch of 3", || d.encode(&obs3, false)) {
            r.rejects(
                "predict with the condition of a batch of 3 for a batch of 2",
                || d.predict(sample, t, &cond3, false),
            );
        }
    });
}
