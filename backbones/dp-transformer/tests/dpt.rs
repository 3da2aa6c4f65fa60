//! DP-T: parameter count, names, masks, shapes and error paths.
use std::collections::HashMap;

use tch::{Device, Kind, Tensor};
use vadf_api::testing::fixtures;
use vadf_api::{BuildContext, Denoiser, ObsBatch, PolicyDims, Registry};
use vadf_dp_transformer::{DpTransformer, DpTransformerError, TransformerConfig};

/// One intra-op thread: on a small shared machine OpenMP's spin-waiting
/// otherwise dominates these tiny networks (15x slower measured on 2 busy cores).
fn one_thread() {
    tch::set_num_threads(1);
}

/// DP's Push-T low-dim policy dims (`train_diffusion_transformer_lowdim_pusht_workspace.yaml`
/// with `task: pusht_lowdim`): obs 20, action 2, horizon 16, n_obs_steps 2.
fn pusht_dims() -> PolicyDims {
    fixtures::dims(20, 2, 16)
}

fn tiny() -> TransformerConfig {
    TransformerConfig {
        input_dim: 2,
        output_dim: 2,
        horizon: 6,
        n_obs_steps: 2,
        cond_dim: 3,
        n_layer: 2,
        n_head: 2,
        n_emb: 16,
        p_drop_emb: 0.0,
        p_drop_attn: 0.0,
        causal_attn: true,
        time_as_cond: true,
        n_cond_layers: 0,
    }
}

fn ctx<'a>(registry: &'a Registry, policy: PolicyDims) -> BuildContext<'a> {
    fixtures::context(registry, policy)
        .with_file("/tmp/vadf-test/config.toml")
        .with_key("backbone")
        .with_seed(3)
}

#[test]
fn pusht_lowdim_parameter_count_matches_dp() {
    one_thread();
    let d = DpTransformer::new(TransformerConfig::pusht_lowdim(), Device::Cpu, 0).unwrap();
    assert_eq!(d.num_parameters(), 8_965_122);
}

#[test]
fn plugin_defaults_are_dp_pusht_and_count_matches() {
    one_thread();
    let reg = Registry::with_builtins().unwrap();
    let table: vadf_api::toml::Table = "kind = \"dp-transformer\"".parse().unwrap();
    let c = ctx(&reg, pusht_dims());
    reg.validate(&c, vadf_api::PluginKind::Denoiser, &table)
        .unwrap();
    let d = reg.build_denoiser(&c, &table).unwrap();
    let n: i64 = d
        .var_store()
        .trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum();
    assert_eq!(n, 8_965_122);
}

#[test]
fn names_mirror_dp_state_dict() {
    one_thread();
    let d = DpTransformer::new(TransformerConfig::pusht_lowdim(), Device::Cpu, 0).unwrap();
    let vars = d.var_store().variables();
    for (name, shape) in [
        ("model.pos_emb", vec![1, 16, 256]),
        ("model.cond_pos_emb", vec![1, 3, 256]),
        ("model.input_emb.weight", vec![256, 2]),
        ("model.cond_obs_emb.weight", vec![256, 20]),
        ("model.encoder.0.weight", vec![1024, 256]),
        ("model.encoder.2.bias", vec![256]),
        (
            "model.decoder.layers.7.self_attn.in_proj_weight",
            vec![768, 256],
        ),
        (
            "model.decoder.layers.7.multihead_attn.out_proj.weight",
            vec![256, 256],
        ),
        ("model.decoder.layers.0.linear1.weight", vec![1024, 256]),
        ("model.decoder.layers.0.norm3.bias", vec![256]),
        ("model.ln_f.weight", vec![256]),
        ("model.head.weight", vec![2, 256]),
    ] {
        assert_eq!(vars[name].size(), shape, "{name}");
    }
    // pos embs, input_emb, cond_obs_emb, MLP encoder, 8 layers of 18 tensors, ln_f, head
    assert_eq!(vars.len(), 2 + 2 + 2 + 4 + 8 * 18 + 2 + 2);
}

#[test]
fn init_follows_dp_init_weights_and_is_seeded() {
    one_thread();
    let a = DpTransformer::new(tiny(), Device::Cpu, 5).unwrap();
    let b = DpTransformer::new(tiny(), Device::Cpu, 5).unwrap();
    let c = DpTransformer::new(tiny(), Device::Cpu, 6).unwrap();
    let (va, vb, vc) = (
        a.var_store().variables(),
        b.var_store().variables(),
        c.var_store().variables(),
    );
    let w = "model.decoder.layers.1.linear1.weight";
    assert!(va[w].equal(&vb[w]));
    assert!(!va[w].equal(&vc[w]));
    let big = DpTransformer::new(TransformerConfig::pusht_lowdim(), Device::Cpu, 1).unwrap();
    let v = big.var_store().variables();
    let std = v["model.decoder.layers.0.linear1.weight"]
        .std(true)
        .double_value(&[]);
    assert!((std - 0.02).abs() < 0.001, "std {std}");
    assert_eq!(
        v["model.decoder.layers.0.linear1.bias"]
            .abs()
            .sum(Kind::Float)
            .double_value(&[]),
        0.0
    );
    assert_eq!(
        v["model.ln_f.weight"].mean(Kind::Float).double_value(&[]),
        1.0
    );
    assert!(v["model.cond_pos_emb"].std(true).double_value(&[]) > 0.01);
}

#[test]
fn masks_are_dp_masks() {
    one_thread();
    let d = DpTransformer::new(tiny(), Device::Cpu, 0).unwrap();
    let m = d.model().mask().unwrap();
    assert_eq!(m.size(), vec![6, 6]);
    assert_eq!(m.double_value(&[0, 0]), 0.0);
    assert_eq!(m.double_value(&[0, 1]), f64::NEG_INFINITY);
    assert_eq!(m.double_value(&[3, 2]), 0.0);
    let mm = d.model().memory_mask().unwrap();
    assert_eq!(mm.size(), vec![6, 3]);
    // t >= s - 1: token 0 sees time and obs 0; token 1 sees everything.
    assert_eq!(mm.double_value(&[0, 1]), 0.0);
    assert_eq!(mm.double_value(&[0, 2]), f64::NEG_INFINITY);
    assert_eq!(mm.double_value(&[1, 2]), 0.0);
}

fn obs(b: i64, to: i64, d: i64) -> ObsBatch {
    ObsBatch {
        state: Tensor::randn([b, to, d], (Kind::Float, Device::Cpu)),
        image: None,
        points: None,
    }
}

#[test]
fn causal_output_ignores_later_tokens_and_later_obs() {
    one_thread();
    tch::manual_seed(0);
    let d = DpTransformer::new(tiny(), Device::Cpu, 1).unwrap();
    let cond = d.encode(&obs(2, 2, 3), false).unwrap();
    let x = Tensor::randn([2, 6, 2], (Kind::Float, Device::Cpu));
    let t = Tensor::from_slice(&[3i64, 70]);
    let y = d.predict(&x, &t, &cond, false).unwrap();
    assert_eq!(y.size(), vec![2, 6, 2]);
    let maxdiff = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]);
    // changing the last action token changes only the last output
    let x2 = x.copy();
    let _ = x2.narrow(1, 5, 1).fill_(4.0);
    let y2 = d.predict(&x2, &t, &cond, false).unwrap();
    assert!(maxdiff(&y.narrow(1, 0, 5), &y2.narrow(1, 0, 5)) < 1e-7);
    assert!(maxdiff(&y.narrow(1, 5, 1), &y2.narrow(1, 5, 1)) > 1e-4);
    // changing obs token 1 (memory position 2) leaves output 0 untouched
    let c2 = cond.copy();
    let _ = c2.narrow(1, 1, 1).fill_(20.0);
    let y3 = d.predict(&x, &t, &c2, false).unwrap();
    let (d0, d1) = (
        maxdiff(&y.narrow(1, 0, 1), &y3.narrow(1, 0, 1)),
        maxdiff(&y.narrow(1, 1, 5), &y3.narrow(1, 1, 5)),
    );
    assert!(d0 < 1e-7 && d1 > 1e-5, "{d0} {d1}");
    // the timestep matters
    let y4 = d
        .predict(&x, &Tensor::from_slice(&[4i64, 70]), &cond, false)
        .unwrap();
    assert!(!y
        .narrow(0, 0, 1)
        .allclose(&y4.narrow(0, 0, 1), 1e-5, 1e-5, false));
    assert!(y
        .narrow(0, 1, 1)
        .allclose(&y4.narrow(0, 1, 1), 1e-6, 1e-6, false));
}

#[test]
fn variants_build_and_run() {
    one_thread();
    for (n_cond_layers, causal) in [(2, true), (0, false), (1, false)] {
        let cfg = TransformerConfig {
            n_cond_layers,
            causal_attn: causal,
            ..tiny()
        };
        let d = DpTransformer::new(cfg, Device::Cpu, 0).unwrap();
        let cond = d.encode(&obs(3, 4, 3), true).unwrap();
        assert_eq!(cond.size(), vec![3, 2, 3]);
        let x = Tensor::randn([3, 6, 2], (Kind::Float, Device::Cpu));
        let y = d
            .predict(&x, &Tensor::from_slice(&[0i64, 1, 2]), &cond, true)
            .unwrap();
        assert_eq!(y.size(), vec![3, 6, 2]);
    }
    // DP's encoder-only (BERT) variant: time as a token, no obs condition.
    let cfg = TransformerConfig {
        time_as_cond: false,
        cond_dim: 0,
        ..tiny()
    };
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let m = vadf_dp_transformer::TransformerForDiffusion::new(vs.root() / "model", &cfg).unwrap();
    assert_eq!(vs.variables()["model.pos_emb"].size(), vec![1, 7, 16]);
    let y = m.forward(
        &Tensor::zeros([2, 6, 2], (Kind::Float, Device::Cpu)),
        &Tensor::from(3i64),
        None,
        false,
    );
    assert_eq!(y.size(), vec![2, 6, 2]);
}

#[test]
fn bad_inputs_are_named_errors() {
    one_thread();
    let d = DpTransformer::new(tiny(), Device::Cpu, 0).unwrap();
    let cond = d.encode(&obs(2, 2, 3), false).unwrap();
    let t = Tensor::from_slice(&[1i64, 2]);
    let x = Tensor::zeros([2, 5, 2], (Kind::Float, Device::Cpu));
    let e = d.predict(&x, &t, &cond, false).unwrap_err().to_string();
    assert!(
        e.contains("sample") && e.contains("[B, 6, 2]") && e.contains("[2, 5, 2]"),
        "{e}"
    );
    let x = Tensor::zeros([2, 6, 2], (Kind::Float, Device::Cpu));
    let e = d
        .predict(&x, &Tensor::from_slice(&[1.0f32, 2.0]), &cond, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("timesteps") && e.contains("int64"), "{e}");
    let e = d
        .predict(
            &x,
            &t,
            &Tensor::zeros([2, 2, 4], (Kind::Float, Device::Cpu)),
            false,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("cond") && e.contains("[2, 2, 3]"), "{e}");
    let e = d.encode(&obs(2, 1, 3), false).unwrap_err().to_string();
    assert!(e.contains("obs.state"), "{e}");
}

#[test]
fn load_state_dict_names_missing_and_misshaped() {
    one_thread();
    let src = DpTransformer::new(tiny(), Device::Cpu, 9).unwrap();
    let mut dst = DpTransformer::new(tiny(), Device::Cpu, 1).unwrap();
    let mut map: HashMap<String, Tensor> = src.var_store().variables();
    map.insert(
        "model.mask".into(),
        Tensor::zeros([6, 6], (Kind::Float, Device::Cpu)),
    );
    map.insert(
        "model._dummy_variable".into(),
        Tensor::zeros([0], (Kind::Float, Device::Cpu)),
    );
    let report = dst.load_state_dict(&map).unwrap();
    assert_eq!(report.unused, vec!["model._dummy_variable", "model.mask"]);
    assert_eq!(report.loaded, src.var_store().variables().len());
    let (a, b) = (src.var_store().variables(), dst.var_store().variables());
    for (k, v) in &a {
        assert!(v.equal(&b[k]), "{k}");
    }

    map.remove("model.head.bias");
    map.insert(
        "model.pos_emb".into(),
        Tensor::zeros([1, 7, 16], (Kind::Float, Device::Cpu)),
    );
    let before = dst.var_store().variables()["model.ln_f.weight"].copy();
    let err = dst.load_state_dict(&map).unwrap_err();
    match &err {
        DpTransformerError::Weights(vadf_nn::NnError::Weights(r)) => {
            assert_eq!(r.missing, vec![("model.head.bias".to_string(), vec![2])]);
            assert_eq!(
                r.mismatched,
                vec![("model.pos_emb".into(), vec![1, 6, 16], vec![1, 7, 16])]
            );
        }
        other => panic!("unexpected {other}"),
    }
    let msg = err.to_string();
    assert!(
        msg.contains("model.head.bias") && msg.contains("[1, 6, 16]") && msg.contains("[1, 7, 16]"),
        "{msg}"
    );
    // nothing changed on failure
    assert!(before.equal(&dst.var_store().variables()["model.ln_f.weight"]));
}

#[test]
fn config_errors_name_the_key() {
    one_thread();
    let reg = Registry::with_builtins().unwrap();
    let c = ctx(&reg, pusht_dims());
    for (toml, key, word) in [
        (
            "kind = \"dp-transformer\"\nn_head = 3",
            "n_head",
            "divisible",
        ),
        (
            "kind = \"dp-transformer\"\nobs_as_cond = false",
            "obs_as_cond",
            "not supported",
        ),
        ("kind = \"dp-transformer\"\nn_layer = 0", "n_layer", "range"),
        (
            "kind = \"dp-transformer\"\nn_layers = 4",
            "n_layers",
            "unknown field",
        ),
        (
            "kind = \"dp-transformer\"\nweights = \"nope.safetensors\"",
            "weights",
            "does not exist",
        ),
    ] {
        let table: vadf_api::toml::Table = toml.parse().unwrap();
        let e = reg
            .validate(&c, vadf_api::PluginKind::Denoiser, &table)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("backbone") && e.contains(key) && e.contains(word),
            "{toml}: {e}"
        );
    }
}

#[test]
fn weight_decay_group_is_dp_split() {
    one_thread();
    let d = DpTransformer::new(tiny(), Device::Cpu, 0).unwrap();
    let names = d.weight_decay_names();
    assert!(names.contains(&"model.decoder.layers.0.self_attn.in_proj_weight".to_string()));
    assert!(names.contains(&"model.head.weight".to_string()));
    assert!(!names.iter().any(|n| n.contains("norm")
        || n.contains("ln_f")
        || n.ends_with("pos_emb")
        || n.ends_with("bias")));
    // tiny: input, cond_obs, enc 0/2, head = 5 linears; 2 layers * (2 in_proj + 2 out_proj + 2 ff)
    assert_eq!(names.len(), 5 + 2 * 6);
}
