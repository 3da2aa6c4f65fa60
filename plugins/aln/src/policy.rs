//! The softmax policy over timesteps that `aln` and `kim` train by REINFORCE
//! with an entropy bonus, and the batch reduction of the REINFORCE term.
use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Kind, Tensor};
use vadf_api::ComponentState;
use vadf_nn::optim::{Adam, AdamConfig};

use crate::{cumulative, draw_weighted, AlnError};

/// How the REINFORCE term `−r_b log π(k_b)` is reduced over the batch of B.
///
/// With rewards r̄(k) in expectation, the objective's fixed point is
/// π ∝ exp(r̄(k)/λ) for `mean` and π ∝ exp(B·r̄(k)/λ) for `sum`: `sum`
/// acts as `mean` with λ/B.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Reduction {
    /// `mean_b` (the paper; default): the tilt does not depend on B.
    #[default]
    Mean,
    /// `Σ_b`: B times `mean`'s REINFORCE term against the same entropy bonus.
    Sum,
}

/// c_k = Σ_{b: k_b = k} r_b (divided by B for [`Reduction::Mean`]), so that
/// the batch's REINFORCE term is the dense `−Σ_k c_k log π(k)`.
pub(crate) fn coefficients(
    ts: &[i64],
    rewards: &[f64],
    k: usize,
    reduction: Reduction,
) -> Vec<f32> {
    let b = ts.len() as f64;
    let mut c = vec![0f32; k];
    for (&t, &r) in ts.iter().zip(rewards) {
        c[t as usize] += match reduction {
            Reduction::Mean => r / b,
            Reduction::Sum => r,
        } as f32;
    }
    c
}

/// π(k) = softmax over K of `net(input)` (one logit per timestep), in its own
/// CPU VarStore with its own Adam; each [`SoftmaxPolicy::step`] minimises
/// `−Σ_k c_k log π(k) − λ H(π)`.
pub(crate) struct SoftmaxPolicy<M> {
    vs: nn::VarStore,
    net: M,
    input: Tensor,
    opt: Adam,
    probs: Vec<f64>,
    cum: Vec<f64>,
    /// log π with its autograd graph, from the forward that computed `probs`
    /// (the current weights): the next step back-propagates through it
    /// instead of running the same forward again.
    pub(crate) lp_graph: Option<Tensor>,
}

impl<M: Module> SoftmaxPolicy<M> {
    /// `net` maps `input` to K logits and holds the variables of `vs`.
    pub(crate) fn new(vs: nn::VarStore, net: M, input: Tensor, lr: f64) -> Self {
        let opt = Adam::new(
            &vs,
            AdamConfig {
                lr,
                ..Default::default()
            },
        );
        let mut p = SoftmaxPolicy {
            vs,
            net,
            input,
            opt,
            probs: vec![],
            cum: vec![],
            lp_graph: None,
        };
        p.refresh();
        p
    }

    pub(crate) fn probs(&self) -> &[f64] {
        &self.probs
    }

    /// A timestep drawn from π with the uniform draw `u`.
    pub(crate) fn draw(&self, u: f64) -> i64 {
        draw_weighted(&self.cum, u) as i64
    }

    fn log_probs(&self) -> Tensor {
        self.net
            .forward(&self.input)
            .view([-1])
            .log_softmax(0, Kind::Float)
    }

    /// Recomputes π from the current weights; the forward keeps its graph
    /// for the next [`SoftmaxPolicy::step`], so a step costs one forward, one
    /// backward and one Adam step (not two forwards).
    fn refresh(&mut self) {
        let lp = self.log_probs();
        let p = tch::no_grad(|| lp.detach().exp().to_kind(Kind::Double));
        let p: Vec<f64> = Vec::<f64>::try_from(&p).unwrap_or_default();
        self.cum = cumulative(&p);
        self.probs = p;
        self.lp_graph = Some(lp);
    }

    /// One Adam step on `−Σ_k c_k log π(k) − λ H(π)` (c from [`coefficients`]).
    pub(crate) fn step(&mut self, c: &[f32], entropy_coef: f64) -> Result<(), AlnError> {
        let c = Tensor::from_slice(c);
        self.opt.zero_grad();
        // the graph of the forward that gave the π the batch was drawn from
        // (the weights have not changed since)
        let lp = match self.lp_graph.take() {
            // (a refresh under a caller's no_grad has no graph to reuse)
            Some(lp) if lp.requires_grad() => lp,
            _ => self.log_probs(),
        };
        let h = -(lp.exp() * &lp).sum(Kind::Float);
        let loss = -(c * &lp).sum(Kind::Float) - h * entropy_coef;
        loss.f_backward()?;
        self.opt.step();
        self.refresh();
        Ok(())
    }

    /// `json` (an object) with `adam_step` added, and the weights (`net.*`)
    /// and Adam moments (`adam.*`) followed by `extra` tensors.
    pub(crate) fn save(
        &self,
        mut json: serde_json::Value,
        extra: Vec<(String, Tensor)>,
    ) -> ComponentState {
        json["adam_step"] = self.opt.step_count().into();
        let mut tensors: Vec<(String, Tensor)> = self
            .vs
            .variables()
            .into_iter()
            .map(|(n, t)| (format!("net.{n}"), t.detach().copy()))
            .collect();
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        tensors.extend(
            self.opt
                .state_tensors("adam.")
                .into_iter()
                .map(|(n, t)| (n, t.copy())),
        );
        tensors.extend(extra);
        ComponentState { json, tensors }
    }

    /// Restores the weights, Adam moments and step saved by [`SoftmaxPolicy::save`].
    pub(crate) fn load(&mut self, state: &ComponentState) -> Result<(), AlnError> {
        vadf_nn::load_strict(
            &self.vs,
            &vadf_nn::strip_prefix(&state.tensors, "net"),
            |_| false,
        )
        .map_err(|e| AlnError::from(e.map_names(|n| format!("net.{n}"))))?;
        let adam_step = state
            .json
            .get("adam_step")
            .and_then(|v| v.as_u64())
            .ok_or_else(|| AlnError::State("`adam_step` is missing".into()))?;
        self.opt.load_state(adam_step, &state.tensors, "adam.")?;
        self.refresh();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_divides_the_summed_coefficients_by_the_batch() {
        let ts = [0, 2, 2, 1];
        let r = [1.0, 0.5, 0.25, -2.0];
        assert_eq!(
            coefficients(&ts, &r, 3, Reduction::Sum),
            vec![1.0, -2.0, 0.75]
        );
        assert_eq!(
            coefficients(&ts, &r, 3, Reduction::Mean),
            vec![0.25, -0.5, 0.1875]
        );
    }
}
