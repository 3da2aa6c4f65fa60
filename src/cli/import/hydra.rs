//! A Diffusion Policy workspace checkpoint's hydra config → a vadf config.
//!
//! The input is the plain JSON `tools/export_dp_ckpt.py --cfg-json` rebuilds
//! from the pickled OmegaConf `cfg` (whole-value interpolations resolved).
//! Supported: `DiffusionUnetLowdimPolicy` with its observation as global
//! condition (DP-C low-dim) and `DiffusionTransformerLowdimPolicy` (DP-T
//! low-dim), each with a diffusers `DDPMScheduler` or `DDIMScheduler`.
//! Anything else is refused with what to do instead.
use serde_json::Value;
use vadf_api::{Result, VadfError};

/// The policy classes this translation knows, with the vadf backbone and
/// the `policy.model` keys it takes.
const POLICIES: [(&str, &str, &[&str]); 2] = [
    (
        "diffusion_policy.policy.diffusion_unet_lowdim_policy.DiffusionUnetLowdimPolicy",
        "dp-unet",
        &["diffusion_step_embed_dim", "down_dims", "kernel_size", "n_groups", "cond_predict_scale"],
    ),
    (
        "diffusion_policy.policy.diffusion_transformer_lowdim_policy.DiffusionTransformerLowdimPolicy",
        "dp-transformer",
        &[
            "n_layer",
            "n_head",
            "n_emb",
            "p_drop_emb",
            "p_drop_attn",
            "causal_attn",
            "time_as_cond",
            "obs_as_cond",
            "n_cond_layers",
        ],
    ),
];

fn bad(key: &str, why: impl Into<String>) -> VadfError {
    VadfError::invalid(format!("checkpoint cfg `{key}`"), why.into())
}

fn at<'a>(cfg: &'a Value, path: &str) -> Option<&'a Value> {
    path.split('.').try_fold(cfg, |v, k| v.get(k))
}

fn int(cfg: &Value, path: &str) -> Result<i64> {
    match at(cfg, path) {
        Some(Value::Number(n)) if n.is_i64() => Ok(n.as_i64().unwrap_or_default()),
        Some(v) => Err(bad(
            path,
            format!("{v} is not an integer (an unresolved interpolation?)"),
        )),
        None => Err(bad(path, "missing")),
    }
}

fn flag(cfg: &Value, path: &str, default: bool) -> Result<bool> {
    match at(cfg, path) {
        None | Some(Value::Null) => Ok(default),
        Some(Value::Bool(b)) => Ok(*b),
        Some(v) => Err(bad(path, format!("{v} is not true or false"))),
    }
}

/// A JSON scalar or array of scalars as a TOML value.
fn toml_value(path: &str, v: &Value) -> Result<toml::Value> {
    Ok(match v {
        Value::Bool(b) => toml::Value::Boolean(*b),
        Value::Number(n) if n.is_i64() => toml::Value::Integer(n.as_i64().unwrap_or_default()),
        Value::Number(n) => toml::Value::Float(n.as_f64().unwrap_or(f64::NAN)),
        Value::String(s) => toml::Value::String(s.clone()),
        Value::Array(a) => toml::Value::Array(
            a.iter()
                .map(|x| toml_value(path, x))
                .collect::<Result<_>>()?,
        ),
        _ => return Err(bad(path, format!("{v} has no TOML form"))),
    })
}

/// The vadf config (TOML text, named `name`) of the checkpoint's `cfg`.
pub fn vadf_config(cfg: &Value, name: &str) -> Result<String> {
    let target = at(cfg, "policy._target_")
        .and_then(Value::as_str)
        .unwrap_or("");
    let Some(&(_, kind, model_keys)) = POLICIES.iter().find(|p| p.0 == target) else {
        let known: Vec<&str> = POLICIES.iter().map(|p| p.0).collect();
        return Err(bad(
            "policy._target_",
            format!(
                "{target:?} is not supported by --ckpt yet (only {}); export its state_dict with \
                 tools/export_dp_ckpt.py and pass --state-dict with a vadf config",
                known.join(", ")
            ),
        ));
    };
    if !flag(cfg, "obs_as_global_cond", true)? || flag(cfg, "obs_as_local_cond", false)? {
        return Err(bad(
            "obs_as_global_cond",
            "vadf's dp-unet conditions on the observation globally; this policy uses local \
             conditioning or inpainting, which vadf does not have",
        ));
    }
    if flag(cfg, "pred_action_steps_only", false)? {
        return Err(bad(
            "pred_action_steps_only",
            "true is not supported (vadf predicts the whole horizon)",
        ));
    }
    let model = "policy.model";
    let mut policy = toml::Table::new();
    for (key, src) in [
        ("state_dim", "obs_dim"),
        ("action_dim", "action_dim"),
        ("horizon", "horizon"),
        ("n_obs_steps", "n_obs_steps"),
        ("n_action_steps", "n_action_steps"),
    ] {
        policy.insert(key.into(), toml::Value::Integer(int(cfg, src)?));
    }
    let mut backbone = toml::Table::new();
    backbone.insert("kind".into(), kind.into());
    for &key in model_keys {
        let path = format!("{model}.{key}");
        let v = at(cfg, &path).ok_or_else(|| bad(&path, "missing"))?;
        backbone.insert(key.into(), toml_value(&path, v)?);
    }
    let sched = at(cfg, "policy.noise_scheduler")
        .and_then(Value::as_object)
        .ok_or_else(|| bad("policy.noise_scheduler", "missing"))?;
    let kind = match sched.get("_target_").and_then(Value::as_str).unwrap_or("") {
        t if t.ends_with("DDPMScheduler") => "ddpm",
        t if t.ends_with("DDIMScheduler") => "ddim",
        t => {
            return Err(bad(
                "policy.noise_scheduler._target_",
                format!("{t:?}: vadf has diffusers' DDPMScheduler and DDIMScheduler"),
            ))
        }
    };
    let mut noise = toml::Table::new();
    noise.insert("kind".into(), kind.into());
    for (key, v) in sched
        .iter()
        .filter(|(k, v)| *k != "_target_" && !v.is_null())
    {
        // Keys diffusers has and vadf lacks are refused by the noise table's schema.
        let path = format!("policy.noise_scheduler.{key}");
        noise.insert(key.clone(), toml_value(&path, v)?);
    }
    let mut t = toml::Table::new();
    t.insert("name".into(), name.into());
    t.insert("device".into(), "cpu".into());
    t.insert("policy".into(), policy.into());
    t.insert("backbone".into(), backbone.into());
    t.insert("noise".into(), noise.into());
    let body = toml::to_string(&t).map_err(|e| VadfError::invalid("config", e.to_string()))?;
    Ok(format!(
        "# Written by `vadf import dp --ckpt` from the checkpoint's hydra config ({target}).\n\
         # Add [dataset], [robot], [scheduler] and [eval] to train or evaluate with it.\n{body}"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Value {
        serde_json::json!({
            "obs_dim": 3, "action_dim": 2, "horizon": 8, "n_obs_steps": 2, "n_action_steps": 4,
            "obs_as_global_cond": true,
            "policy": {
                "_target_": POLICIES[0].0,
                "model": {"diffusion_step_embed_dim": 8, "down_dims": [8, 16], "kernel_size": 5,
                          "n_groups": 4, "cond_predict_scale": true, "global_cond_dim": "${eval: 6}"},
                "noise_scheduler": {"_target_": "diffusers.schedulers.scheduling_ddpm.DDPMScheduler",
                                    "num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2",
                                    "clip_sample": true, "prediction_type": "epsilon"}
            }
        })
    }

    #[test]
    fn a_lowdim_unet_cfg_becomes_the_vadf_tables() {
        let t: toml::Table = toml::from_str(&vadf_config(&cfg(), "x").unwrap()).unwrap();
        assert_eq!(t["policy"]["state_dim"].as_integer(), Some(3));
        assert_eq!(
            t["backbone"]["down_dims"].as_array().map(|a| a.len()),
            Some(2)
        );
        assert_eq!(t["noise"]["kind"].as_str(), Some("ddpm"));
        assert_eq!(
            t["noise"]["beta_schedule"].as_str(),
            Some("squaredcos_cap_v2")
        );
    }

    #[test]
    fn what_vadf_lacks_is_refused_with_the_key() {
        let mut c = cfg();
        c["policy"]["_target_"] =
            "diffusion_policy.policy.diffusion_transformer_lowdim_policy.X".into();
        let e = vadf_config(&c, "x").unwrap_err().to_string();
        assert!(
            e.contains("policy._target_") && e.contains("--state-dict"),
            "{e}"
        );
        let mut c = cfg();
        c["obs_as_global_cond"] = false.into();
        assert!(vadf_config(&c, "x")
            .unwrap_err()
            .to_string()
            .contains("obs_as_global_cond"));
        let mut c = cfg();
        c["horizon"] = "${eval:'16'}".into();
        let e = vadf_config(&c, "x").unwrap_err().to_string();
        assert!(
            e.contains("`horizon`") && e.contains("not an integer"),
            "{e}"
        );
    }
}
