//! The checkpointable Adam(W) against libtorch's own AdamW.
use tch::{nn, nn::Module, nn::OptimizerConfig, Device, Kind, Tensor};
use vadf_nn::optim::{Adam, AdamConfig};

fn model(seed: i64) -> (nn::VarStore, nn::Sequential) {
    tch::manual_seed(seed);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = nn::seq()
        .add(nn::linear(vs.root() / "a", 4, 8, Default::default()))
        .add_fn(|x| x.tanh())
        .add(nn::linear(vs.root() / "b", 8, 2, Default::default()));
    (vs, net)
}

#[test]
fn matches_torch_adamw() {
    tch::set_num_threads(1);
    let (vs1, net1) = model(0);
    let (mut vs2, net2) = model(0);
    // The seed is process-global and other tests in this binary reseed it
    // concurrently: copy the weights instead of relying on two seeded inits.
    vs2.copy(&vs1).unwrap();
    let cfg = AdamConfig {
        lr: 1e-2,
        beta1: 0.95,
        beta2: 0.999,
        eps: 1e-8,
        weight_decay: 0.1,
    };
    let mut ours = Adam::new(&vs1, cfg);
    let mut theirs = nn::adamw(0.95, 0.999, 0.1).build(&vs2, 1e-2).unwrap();
    tch::manual_seed(1);
    let x = Tensor::randn([16, 4], (Kind::Float, Device::Cpu));
    let y = Tensor::randn([16, 2], (Kind::Float, Device::Cpu));
    for step in 0..20 {
        let lr = 1e-2 * (1.0 - step as f64 / 40.0);
        ours.set_lr(lr);
        theirs.set_lr(lr);
        ours.zero_grad();
        (net1.forward(&x) - &y)
            .square()
            .mean(Kind::Float)
            .backward();
        ours.step();
        theirs.zero_grad();
        (net2.forward(&x) - &y)
            .square()
            .mean(Kind::Float)
            .backward();
        theirs.step();
    }
    let v2 = vs2.variables();
    for (name, t) in vs1.variables() {
        let d = (&t - &v2[&name]).abs().max().double_value(&[]);
        assert!(d < 1e-6, "{name}: max |ours − torch| = {d}");
    }
}

#[test]
fn a_zero_learning_rate_moves_nothing_and_keeps_weights_finite() {
    // the cosine schedule's first warm-up step has lr 0; a parameter with a
    // zero gradient has v = 0 there
    let (vs, net) = model(0);
    let before: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(n, t)| (n, t.detach().copy()))
        .collect();
    let mut opt = Adam::new(
        &vs,
        AdamConfig {
            lr: 0.0,
            ..Default::default()
        },
    );
    opt.zero_grad();
    let x = Tensor::zeros([4, 4], (Kind::Float, Device::Cpu));
    net.forward(&x).sum(Kind::Float).backward();
    opt.step();
    let after = vs.variables();
    for (name, old) in before {
        assert!(after[&name].equal(&old), "{name} moved with lr 0");
    }
}

#[test]
fn decay_filter_and_clipping() {
    let (vs, _) = model(0);
    let before = vs.variables();
    let snapshot: Vec<(String, Tensor)> = before
        .iter()
        .map(|(n, t)| (n.clone(), t.detach().copy()))
        .collect();
    let cfg = AdamConfig {
        lr: 0.1,
        weight_decay: 0.5,
        ..Default::default()
    };
    let mut opt = Adam::with_decay_filter(&vs, cfg, |_, t| t.dim() >= 2);
    // zero gradients: only decoupled decay moves the weights
    opt.zero_grad();
    let s: Tensor = vs
        .variables()
        .values()
        .map(|t| t.sum(Kind::Float) * 0.0)
        .sum();
    s.backward();
    assert!(opt.clip_grad_norm(1.0).double_value(&[]) == 0.0);
    opt.step();
    let after = vs.variables();
    for (name, old) in snapshot {
        let new = &after[&name];
        if old.dim() >= 2 {
            assert!(
                new.allclose(&(&old * 0.95), 1e-6, 1e-7, false),
                "{name} decays"
            );
        } else {
            assert!(new.equal(&old), "{name} has no decay");
        }
    }
    // a large gradient is scaled to the clip norm
    opt.zero_grad();
    let s: Tensor = vs
        .variables()
        .values()
        .map(|t| t.sum(Kind::Float) * 100.0)
        .sum();
    s.backward();
    let norm = opt.clip_grad_norm(1.0).double_value(&[]);
    assert!(norm > 1.0);
    let after: f64 = vs
        .variables()
        .values()
        .map(|t| t.grad().square().sum(Kind::Double).double_value(&[]))
        .sum::<f64>()
        .sqrt();
    assert!((after - 1.0).abs() < 1e-4, "clipped norm {after}");
    // a gradient under the norm is left as it is
    opt.zero_grad();
    let small: Tensor = vs
        .variables()
        .values()
        .map(|t| t.sum(Kind::Float) * 1e-3)
        .sum();
    small.backward();
    let grads: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(n, t)| (n, t.grad().copy()))
        .collect();
    let norm = opt.clip_grad_norm(1.0).double_value(&[]);
    assert!(norm < 1.0);
    let now = vs.variables();
    for (name, g) in grads {
        assert!(
            g.equal(&now[&name].grad()),
            "{name}: an unclipped gradient changed"
        );
    }
}

#[test]
fn state_round_trips_and_a_wrong_state_is_named() {
    let (vs, net) = model(0);
    let mut opt = Adam::new(&vs, AdamConfig::default());
    let x = Tensor::ones([3, 4], (Kind::Float, Device::Cpu));
    opt.zero_grad();
    net.forward(&x).sum(Kind::Float).backward();
    opt.step();
    let saved: Vec<(String, Tensor)> = opt
        .state_tensors("optimizer.")
        .into_iter()
        .map(|(n, t)| (n, t.copy()))
        .chain([(
            "other.x".to_string(),
            Tensor::ones([1], (Kind::Float, Device::Cpu)),
        )])
        .collect();
    let mut fresh = Adam::new(&vs, AdamConfig::default());
    fresh.load_state(1, &saved, "optimizer.").unwrap();
    assert_eq!(fresh.step_count(), 1);
    for ((n, a), (_, b)) in fresh.state_tensors("").iter().zip(opt.state_tensors("")) {
        assert!(a.equal(&b), "{n}");
    }
    // a buffer of another model
    let (small, _) = {
        let vs = nn::VarStore::new(Device::Cpu);
        let l = nn::linear(vs.root() / "a", 4, 3, Default::default());
        (vs, l)
    };
    let e = Adam::new(&small, AdamConfig::default())
        .load_state(1, &saved, "optimizer.")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("optimiser state")
            && e.contains("`optimizer.m.a.weight`: model [3, 4], weights [8, 4]"),
        "{e}"
    );
    assert!(
        e.contains("`optimizer.m.b.weight` [2, 8] is not a variable"),
        "{e}"
    );
}
