//! The image half of an import: the checkpoint's image encoder against the
//! config's `[backbone.image_encoder]` (present on both sides or neither,
//! the reference's kind), LeRobot's `config.json` vision options, and the
//! image normalisation the source applies (DP's `[-1, 1]` range normaliser,
//! LeRobot's MEAN_STD buffers) against the encoder's.
use vadf_api::{Result, VadfError};
use vadf_dp_unet::names::{dp_normalizer_name, lerobot_buffer_name, Format};
use vadf_runtime::Composition;
use vadf_vision::{EncoderKind, ImageEncoderConfig};

use super::{check_same, dp_unet_config, LeRobotConfig, Network};

/// The config's image encoder, if its backbone has one.
fn encoder(comp: &Composition) -> Option<ImageEncoderConfig> {
    dp_unet_config(comp).ok().and_then(|c| c.image_encoder)
}

/// Checks the checkpoint's image encoder against the config's and returns
/// the source tensors the image normalisation used.
pub(super) fn check(comp: &Composition, net: &Network) -> Result<Vec<String>> {
    let (kind, hint) = match net.names.format {
        Format::DpPolicy | Format::DpPolicyWhole => (EncoderKind::Dp, "\"dp\""),
        Format::LeRobot => (EncoderKind::Lerobot, "\"lerobot\""),
    };
    let enc = match (net.names.image_tensor(), encoder(comp)) {
        (None, None) => return Ok(Vec::new()),
        (Some(t), None) => {
            return Err(VadfError::invalid(
                &net.file,
                format!(
                    "`{t}` is an image encoder's, and the config's backbone has none: add \
                     `[backbone.image_encoder]` with kind = {hint} and `[policy] image_size`"
                ),
            ))
        }
        (None, Some(_)) => {
            return Err(VadfError::invalid(
                &net.file,
                "the config's backbone has an image encoder but the checkpoint has no image \
                 encoder tensors (`obs_encoder.*` in DP's, `diffusion.rgb_encoder.*` in LeRobot's): \
                 a state-only policy needs no `[backbone.image_encoder]`",
            ))
        }
        (Some(_), Some(e)) => e,
    };
    if enc.kind != kind {
        return Err(VadfError::invalid(
            &net.file,
            format!("this checkpoint's image encoder is kind = {hint}; the config's is another"),
        ));
    }
    match kind {
        EncoderKind::Dp => dp_range(net, &enc),
        EncoderKind::Lerobot => lerobot_stats(net, &enc),
    }
}

/// Every element of `name` in the source, if it has the tensor.
fn values(net: &Network, name: &str) -> Result<Option<Vec<f32>>> {
    let Some(t) = net.lookup().map.get(name).map(|t| t.shallow_clone()) else {
        return Ok(None);
    };
    let v = Vec::<f32>::try_from(t.to_kind(tch::Kind::Float).flatten(0, -1)).map_err(|e| {
        VadfError::invalid(
            format!("{}: `{name}`", net.file),
            format!("unreadable: {e}"),
        )
    })?;
    Ok(Some(v))
}

/// DP normalises frames with `get_image_range_normalizer` (scale 2, offset
/// −1) before its encoder: the `dp` encoder's `signed_input`.
fn dp_range(net: &Network, enc: &ImageEncoderConfig) -> Result<Vec<String>> {
    let camera = enc.camera_key();
    let signed = enc.signed_input.unwrap_or(true);
    let mut used = Vec::new();
    for (what, want) in [("scale", 2.0), ("offset", -1.0)] {
        let name = dp_normalizer_name(camera, what);
        let Some(v) = values(net, &name)? else {
            continue;
        };
        if !signed || v.iter().any(|x| (x - want).abs() > 1e-6) {
            return Err(VadfError::invalid(
                &net.file,
                format!(
                    "`{name}` is {v:?}: the `dp` image encoder takes DP's image range \
                     normaliser ([0, 1] to [-1, 1]: scale 2, offset -1) with signed_input = true"
                ),
            ));
        }
        used.push(name);
    }
    Ok(used)
}

/// LeRobot's MEAN_STD image buffers, where the checkpoint has them (older
/// LeRobot; newer keeps them in processor files), must be the encoder's
/// `mean` / `std`.
fn lerobot_stats(net: &Network, enc: &ImageEncoderConfig) -> Result<Vec<String>> {
    let base = lerobot_buffer_name("normalize_inputs", "observation.image");
    let (mean_name, std_name) = (format!("{base}.mean"), format!("{base}.std"));
    let (Some(mean), Some(std)) = (values(net, &mean_name)?, values(net, &std_name)?) else {
        return Ok(Vec::new());
    };
    let same = |ours: Option<[f64; 3]>, theirs: &[f32]| {
        ours.is_some_and(|o| {
            theirs.len() == 3
                && o.iter()
                    .zip(theirs)
                    .all(|(a, b)| (*a as f32 - b).abs() <= 1e-6)
        })
    };
    if !same(enc.mean, &mean) || !same(enc.std, &std) {
        return Err(VadfError::invalid(
            &net.file,
            format!(
                "LeRobot normalises images with mean {mean:?} and std {std:?} (`{base}.*`): set \
                 them as `[backbone.image_encoder] mean` and `std`"
            ),
        ));
    }
    Ok(vec![mean_name, std_name])
}

/// Differences of `config.json`'s vision options from the config's image
/// encoder and `[policy] image_size`.
pub(super) fn lerobot_mismatches(comp: &Composition, lr: &LeRobotConfig, errors: &mut Vec<String>) {
    let cameras: Vec<(&String, &serde_json::Value)> = lr
        .get("input_features")
        .and_then(|f| f.as_object())
        .map(|f| {
            f.iter()
                .filter(|(_, v)| v.get("type").and_then(|t| t.as_str()) == Some("VISUAL"))
                .collect()
        })
        .unwrap_or_default();
    let enc = encoder(comp);
    let Some((key, feature)) = cameras.first() else {
        if enc.is_some() {
            errors.push(
                "the config has an image encoder; config.json has no VISUAL input feature".into(),
            );
        }
        return;
    };
    if cameras.len() > 1 {
        errors.push(format!(
            "{} cameras ({}): one camera per observation is supported",
            cameras.len(),
            cameras
                .iter()
                .map(|(k, _)| k.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    let Some(enc) = enc else {
        errors.push(format!(
            "config.json's `{key}` is an image; add `[backbone.image_encoder] kind = \"lerobot\"`"
        ));
        return;
    };
    let size = comp
        .config
        .policy
        .image_size
        .map(|[h, w]| serde_json::json!([3, h, w]));
    check_same(
        &format!("[policy] image_size (config.json `{key}` shape)"),
        size.unwrap_or_default(),
        feature.get("shape"),
        errors,
    );
    let crop = enc.crop.map(|c| serde_json::json!(c)).unwrap_or_default();
    check_same(
        "[backbone.image_encoder] crop (crop_shape)",
        crop,
        lr.get("crop_shape"),
        errors,
    );
    check_same(
        "[backbone.image_encoder] keypoints (spatial_softmax_num_keypoints)",
        enc.keypoints.unwrap_or(32).into(),
        lr.get("spatial_softmax_num_keypoints"),
        errors,
    );
    for (key, want) in [
        ("vision_backbone", serde_json::json!("resnet18")),
        ("use_group_norm", serde_json::json!(true)),
        ("resize_shape", serde_json::Value::Null),
    ] {
        check_same(
            &format!("{key} (the only supported)"),
            want,
            lr.get(key),
            errors,
        );
    }
}
