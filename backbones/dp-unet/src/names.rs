//! Which tensors of a Diffusion Policy or LeRobot checkpoint are this
//! backbone's weights, under which name, and where their normalisers are:
//! pure functions of the names, for `vadf import`.
use crate::DpUnetError;

/// The checkpoint format the names come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// A DP policy `state_dict` (e.g. from `tools/export_dp_ckpt.py`): the
    /// `ConditionalUnet1D` under `model.` in DP's own names, an image
    /// policy's `obs_encoder.*` (kept as they are: the `dp` image encoder's
    /// names), `normalizer.params_dict.*` and anything else beside it.
    DpPolicy,
    /// A LeRobot diffusion `model.safetensors`: the U-Net under
    /// `diffusion.unet.` in LeRobot's spelling ([`lerobot_to_dp_name`]), an
    /// image policy's `diffusion.rgb_encoder.*` (as the `lerobot` image
    /// encoder's `rgb_encoder.*`; its fixed `pool.pos_grid` buffer is not a
    /// weight), `Normalize` buffers beside it.
    LeRobot,
    /// A DP policy `state_dict` whose network keeps DP's names whole,
    /// `model.` included, as DP-T's variables do ([`NameMap::whole`]).
    DpPolicyWhole,
}

/// The distinct first segments of `names`, sorted and comma-separated (what
/// a checkpoint without the network's tensors holds instead).
fn top_level(names: &[&str]) -> String {
    let mut top: Vec<&str> = names
        .iter()
        .map(|n| n.split('.').next().unwrap_or(n))
        .collect();
    top.sort_unstable();
    top.dedup();
    top.join(", ")
}

/// A checkpoint's tensor names sorted into the backbone's and the rest.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NameMap {
    /// The format.
    pub format: Format,
    /// `(source name, dp-unet name)` of the network's tensors, in source order.
    pub weights: Vec<(String, String)>,
    /// The other names (normalisers, buffers), in source order.
    pub other: Vec<String>,
}

const DP_PREFIX: &str = "model.";
const LEROBOT_PREFIX: &str = "diffusion.unet.";
const LEROBOT_IMAGES: &str = "diffusion.rgb_encoder.";
const DP_IMAGES: &str = "obs_encoder.";
/// The image encoders' names in this backbone.
const IMAGE_PREFIXES: [&str; 2] = ["obs_encoder.", "rgb_encoder."];

impl NameMap {
    /// Sorts `names` of a checkpoint in `format`.
    ///
    /// # Errors
    /// [`DpUnetError::Tensor`] naming a `diffusion.unet.*` name that is no
    /// U-Net parameter; [`DpUnetError::NoNetwork`] when no name is the network's.
    pub fn new<'a>(
        format: Format,
        names: impl IntoIterator<Item = &'a str>,
    ) -> Result<NameMap, DpUnetError> {
        let names: Vec<&str> = names.into_iter().collect();
        let (mut weights, mut other) = (Vec::new(), Vec::new());
        match format {
            Format::DpPolicy => {
                for n in &names {
                    match n.strip_prefix(DP_PREFIX) {
                        Some(rest) => weights.push((n.to_string(), rest.to_string())),
                        None if n.starts_with(DP_IMAGES) => {
                            weights.push((n.to_string(), n.to_string()))
                        }
                        None => other.push(n.to_string()),
                    }
                }
            }
            Format::DpPolicyWhole => {
                // which `model.*` names are weights is the backbone's knowledge
                return Err(DpUnetError::NoNetwork {
                    expected: "the backbone's weight filter (NameMap::whole), not NameMap::new"
                        .into(),
                    top_level: String::new(),
                });
            }
            Format::LeRobot => {
                for n in &names {
                    if let Some(rest) = n.strip_prefix("diffusion.") {
                        if n.starts_with(LEROBOT_IMAGES) {
                            match n.ends_with(".pool.pos_grid") {
                                true => other.push(n.to_string()),
                                false => weights.push((n.to_string(), rest.to_string())),
                            }
                            continue;
                        }
                    }
                    let Some(rest) = n.strip_prefix(LEROBOT_PREFIX) else {
                        other.push(n.to_string());
                        continue;
                    };
                    let dp = lerobot_to_dp_name(rest).ok_or_else(|| DpUnetError::Tensor {
                        name: n.to_string(),
                        message: "not a parameter of LeRobot's U-Net".into(),
                    })?;
                    weights.push((n.to_string(), dp));
                }
            }
        }
        if weights.is_empty() {
            let expected = match format {
                Format::DpPolicy | Format::DpPolicyWhole => {
                    "`model.*` tensors; expected a DP policy state_dict \
                     (tools/export_dp_ckpt.py writes one from a .ckpt)"
                }
                Format::LeRobot => {
                    "`diffusion.unet.*` tensors: not a LeRobot diffusion policy checkpoint"
                }
            };
            return Err(DpUnetError::NoNetwork {
                expected: expected.into(),
                top_level: top_level(&names),
            });
        }
        Ok(NameMap {
            format,
            weights,
            other,
        })
    }

    /// A DP policy `state_dict`'s names for a backbone whose variables are
    /// DP's names unchanged: the weights are the names `is_weight` accepts
    /// (e.g. `vadf_dp_transformer::is_weight_name`: `model.*` but DP's mask
    /// buffers), the rest (buffers, normalisers) is other.
    ///
    /// # Errors
    /// [`DpUnetError::NoNetwork`] when no name is a weight.
    pub fn whole<'a>(
        names: impl IntoIterator<Item = &'a str>,
        is_weight: impl Fn(&str) -> bool,
    ) -> Result<NameMap, DpUnetError> {
        let names: Vec<&str> = names.into_iter().collect();
        let (weights, other): (Vec<&str>, Vec<&str>) = names.iter().partition(|n| is_weight(n));
        if weights.is_empty() {
            return Err(DpUnetError::NoNetwork {
                expected: "`model.*` tensors; expected a DP policy state_dict".into(),
                top_level: top_level(&names),
            });
        }
        Ok(NameMap {
            format: Format::DpPolicyWhole,
            weights: weights
                .iter()
                .map(|n| (n.to_string(), n.to_string()))
                .collect(),
            other: other.iter().map(|n| n.to_string()).collect(),
        })
    }

    /// The source's spelling of a dp-unet variable name (for error messages),
    /// whether or not the source has it.
    pub fn source_name(&self, dp: &str) -> String {
        match self.format {
            Format::DpPolicyWhole => dp.to_string(),
            Format::DpPolicy if dp.starts_with(DP_IMAGES) => dp.to_string(),
            Format::DpPolicy => format!("{DP_PREFIX}{dp}"),
            Format::LeRobot if dp.starts_with("rgb_encoder.") => format!("diffusion.{dp}"),
            Format::LeRobot => format!("{LEROBOT_PREFIX}{}", dp_to_lerobot_name(dp)),
        }
    }

    /// The source name of an image encoder weight, if the checkpoint has one.
    pub fn image_tensor(&self) -> Option<&str> {
        self.weights
            .iter()
            .find(|(_, ours)| IMAGE_PREFIXES.iter().any(|p| ours.starts_with(p)))
            .map(|(src, _)| src.as_str())
    }
}

/// The name of one of DP's `LinearNormalizer` parameters in a policy
/// `state_dict`: `normalizer.params_dict.{key}.{what}` (`what`: `scale` or `offset`).
pub fn dp_normalizer_name(key: &str, what: &str) -> String {
    format!("normalizer.params_dict.{key}.{what}")
}

/// LeRobot's `Normalize` buffer of a feature in a module:
/// (`normalize_inputs`, `observation.state`) → `normalize_inputs.buffer_observation_state`;
/// the statistics are `.min`/`.max` or `.mean`/`.std` under it.
pub fn lerobot_buffer_name(module: &str, feature: &str) -> String {
    format!("{module}.buffer_{}", feature.replace('.', "_"))
}

const UNET_TOP: [&str; 5] = [
    "diffusion_step_encoder",
    "down_modules",
    "mid_modules",
    "up_modules",
    "final_conv",
];

/// Whether segment `i` of `parts` is a `{down,up}_modules.{i}.2` sampling conv
/// (followed by only `weight` / `bias`).
fn is_sampling_conv(parts: &[&str], i: usize) -> bool {
    matches!(parts[0], "down_modules" | "up_modules") && i == 2 && parts[i] == "2"
}

/// The DP `ConditionalUnet1D` name of a LeRobot `DiffusionConditionalUnet1d`
/// parameter (names relative to the U-Net, e.g. without LeRobot's
/// `diffusion.unet.` prefix), or `None` for a name that is not a U-Net
/// parameter. LeRobot (lerobot/common/policies/diffusion/modeling_diffusion.py)
/// computes the same function but names
///
/// - the residual block's two `Conv1dBlock`s `conv1` / `conv2` (DP: `blocks.0` / `blocks.1`);
/// - the down / up sampling convs as bare `Conv1d` / `ConvTranspose1d`
///   (`down_modules.{i}.2.weight`; DP wraps them: `down_modules.{i}.2.conv.weight`).
///
/// Every other name (`diffusion_step_encoder.*`, `cond_encoder.1.*`,
/// `residual_conv.*`, `final_conv.*`) is the same in both.
pub fn lerobot_to_dp_name(name: &str) -> Option<String> {
    let parts: Vec<&str> = name.split('.').collect();
    if !UNET_TOP.contains(&parts[0]) {
        return None;
    }
    let mut out: Vec<&str> = Vec::with_capacity(parts.len() + 1);
    for (i, p) in parts.iter().enumerate() {
        match *p {
            "conv1" => out.extend(["blocks", "0"]),
            "conv2" => out.extend(["blocks", "1"]),
            _ => out.push(*p),
        }
        if is_sampling_conv(&parts, i) && parts.len() == 4 {
            out.push("conv");
        }
    }
    Some(out.join("."))
}

/// LeRobot's spelling of a DP `ConditionalUnet1D` name: the inverse of
/// [`lerobot_to_dp_name`] (names it does not rename come back unchanged).
pub fn dp_to_lerobot_name(name: &str) -> String {
    let parts: Vec<&str> = name.split('.').collect();
    let mut out: Vec<&str> = Vec::with_capacity(parts.len());
    let mut i = 0;
    while i < parts.len() {
        let p = parts[i];
        if p == "blocks" && matches!(parts.get(i + 1), Some(&"0") | Some(&"1")) {
            out.push(if parts[i + 1] == "0" {
                "conv1"
            } else {
                "conv2"
            });
            i += 2;
            continue;
        }
        // `{down,up}_modules.{i}.2.conv.{weight,bias}`: LeRobot's conv is bare
        if !(p == "conv" && i == 3 && parts.len() == 5 && is_sampling_conv(&parts, 2)) {
            out.push(p);
        }
        i += 1;
    }
    out.join(".")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lerobot_names_map_to_dp_names_and_back() {
        for (lr, dp) in [
            (
                "down_modules.0.0.conv1.block.0.weight",
                "down_modules.0.0.blocks.0.block.0.weight",
            ),
            (
                "up_modules.1.1.conv2.block.1.bias",
                "up_modules.1.1.blocks.1.block.1.bias",
            ),
            ("down_modules.1.2.weight", "down_modules.1.2.conv.weight"),
            ("up_modules.0.2.bias", "up_modules.0.2.conv.bias"),
            (
                "mid_modules.0.cond_encoder.1.weight",
                "mid_modules.0.cond_encoder.1.weight",
            ),
            (
                "down_modules.0.0.residual_conv.weight",
                "down_modules.0.0.residual_conv.weight",
            ),
            ("final_conv.0.block.0.weight", "final_conv.0.block.0.weight"),
            (
                "diffusion_step_encoder.3.bias",
                "diffusion_step_encoder.3.bias",
            ),
        ] {
            assert_eq!(lerobot_to_dp_name(lr).unwrap(), dp);
            assert_eq!(dp_to_lerobot_name(dp), lr);
        }
        assert_eq!(lerobot_to_dp_name("rgb_encoder.backbone.0.weight"), None);
    }

    #[test]
    fn dp_policy_names_are_sorted_and_spelled_back() {
        let m = NameMap::new(
            Format::DpPolicy,
            [
                "model.final_conv.1.weight",
                "normalizer.params_dict.obs.scale",
                "_dummy_variable",
            ],
        )
        .unwrap();
        assert_eq!(
            m.weights,
            vec![(
                "model.final_conv.1.weight".to_string(),
                "final_conv.1.weight".to_string()
            )]
        );
        assert_eq!(m.other.len(), 2);
        assert_eq!(
            m.source_name("mid_modules.0.blocks.1.block.0.bias"),
            "model.mid_modules.0.blocks.1.block.0.bias"
        );
        assert_eq!(
            dp_normalizer_name("obs", "scale"),
            "normalizer.params_dict.obs.scale"
        );
        let e = NameMap::new(Format::DpPolicy, ["ema_model.final_conv.1.weight"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("`model.*`") && e.contains("ema_model"), "{e}");
    }

    #[test]
    fn lerobot_names_are_mapped_and_unknown_ones_refused_by_name() {
        let m = NameMap::new(
            Format::LeRobot,
            [
                "diffusion.unet.down_modules.0.2.weight",
                "normalize_inputs.buffer_observation_state.min",
            ],
        )
        .unwrap();
        assert_eq!(m.weights[0].1, "down_modules.0.2.conv.weight");
        assert_eq!(
            m.other,
            vec!["normalize_inputs.buffer_observation_state.min".to_string()]
        );
        assert_eq!(
            m.source_name("up_modules.0.0.blocks.1.block.0.weight"),
            "diffusion.unet.up_modules.0.0.conv2.block.0.weight"
        );
        assert_eq!(
            lerobot_buffer_name("normalize_inputs", "observation.state"),
            "normalize_inputs.buffer_observation_state"
        );
        let e = NameMap::new(Format::LeRobot, ["diffusion.unet.bogus.weight"])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`diffusion.unet.bogus.weight`") && e.contains("not a parameter"),
            "{e}"
        );
        let m = NameMap::new(
            Format::LeRobot,
            [
                "diffusion.unet.final_conv.1.weight",
                "diffusion.rgb_encoder.backbone.0.weight",
                "diffusion.rgb_encoder.pool.pos_grid",
            ],
        )
        .unwrap();
        assert_eq!(m.weights[1].1, "rgb_encoder.backbone.0.weight");
        assert_eq!(
            m.other,
            vec!["diffusion.rgb_encoder.pool.pos_grid".to_string()]
        );
        assert_eq!(
            m.image_tensor(),
            Some("diffusion.rgb_encoder.backbone.0.weight")
        );
        assert_eq!(
            m.source_name("rgb_encoder.out.bias"),
            "diffusion.rgb_encoder.out.bias"
        );
        let dp = NameMap::new(
            Format::DpPolicy,
            [
                "model.final_conv.1.weight",
                "obs_encoder.key_model_map.image.conv1.weight",
            ],
        )
        .unwrap();
        assert_eq!(
            dp.weights[1].1,
            "obs_encoder.key_model_map.image.conv1.weight"
        );
        assert_eq!(
            dp.source_name("obs_encoder.key_model_map.image.bn1.bias"),
            "obs_encoder.key_model_map.image.bn1.bias"
        );
        let e = NameMap::new(Format::LeRobot, ["normalize_inputs.x"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("diffusion.unet.*"), "{e}");
    }
}
