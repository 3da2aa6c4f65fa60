//! Loading weights saved under Diffusion Policy's PyTorch `state_dict` names.
use std::collections::HashMap;

use tch::nn::VarStore;
use tch::Tensor;

use crate::NnError;

/// What [`load_dp_state_dict`] did.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct LoadReport {
    /// Variables of the store that were overwritten (all of them, on success).
    pub loaded: usize,
    /// Names in the input that matched no variable (sorted), e.g. a policy's
    /// normaliser buffers; the caller decides whether that is an error.
    pub unused: Vec<String>,
}

/// Copies `tensors` (PyTorch `state_dict` names, e.g.
/// `down_modules.0.0.blocks.0.block.0.weight`) into the variables of `vs`
/// of the same name. Every variable must be present with the same shape:
/// a missing tensor or a shape mismatch is an error naming it (and both
/// shapes); nothing is written unless every variable can be. Tensors are
/// converted to each variable's kind and device. Names that match no
/// variable are returned in [`LoadReport::unused`].
pub fn load_dp_state_dict(
    vs: &VarStore,
    tensors: &[(String, Tensor)],
) -> Result<LoadReport, NnError> {
    let by_name: HashMap<&str, &Tensor> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    // check everything first
    for (name, var) in &vars {
        let Some(src) = by_name.get(name.as_str()) else {
            let hint = tensors
                .iter()
                .find_map(|(n, _)| n.strip_suffix(name.as_str()).filter(|p| !p.is_empty()))
                .map(|p| {
                    format!("; it has `{p}{name}`: strip the prefix `{p}` (see `strip_prefix`)")
                })
                .unwrap_or_default();
            return Err(NnError::MissingTensor {
                name: name.clone(),
                expected: var.size(),
                available: tensors.len(),
                hint,
            });
        };
        if src.size() != var.size() {
            return Err(NnError::WeightShape {
                name: name.clone(),
                expected: var.size(),
                found: src.size(),
            });
        }
    }
    tch::no_grad(|| -> Result<(), NnError> {
        for (name, var) in &vars {
            let src = by_name[name.as_str()];
            let mut v = var.shallow_clone();
            v.f_copy_(&src.f_to_kind(var.kind())?.f_to_device(var.device())?)?;
        }
        Ok(())
    })?;
    let known: std::collections::HashSet<&str> = vars.iter().map(|(n, _)| n.as_str()).collect();
    let mut unused: Vec<String> = tensors
        .iter()
        .filter(|(n, _)| !known.contains(n.as_str()))
        .map(|(n, _)| n.clone())
        .collect();
    unused.sort();
    Ok(LoadReport {
        loaded: vars.len(),
        unused,
    })
}

/// Keeps the tensors whose name starts with `prefix`, with the prefix removed
/// (e.g. `model.` of a DP policy checkpoint's `state_dicts.model`).
pub fn strip_prefix(tensors: Vec<(String, Tensor)>, prefix: &str) -> Vec<(String, Tensor)> {
    tensors
        .into_iter()
        .filter_map(|(n, t)| n.strip_prefix(prefix).map(|s| (s.to_string(), t)))
        .collect()
}

/// Number of scalar parameters in `vs` (PyTorch's `sum(p.numel() for p in parameters())`).
pub fn count_parameters(vs: &VarStore) -> usize {
    vs.variables().values().map(|t| t.numel()).sum()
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
    let top = *parts.first()?;
    let known = [
        "diffusion_step_encoder",
        "down_modules",
        "mid_modules",
        "up_modules",
        "final_conv",
    ];
    if !known.contains(&top) {
        return None;
    }
    let mut out: Vec<String> = Vec::with_capacity(parts.len() + 1);
    for (i, p) in parts.iter().enumerate() {
        match *p {
            "conv1" => out.extend(["blocks".to_string(), "0".to_string()]),
            "conv2" => out.extend(["blocks".to_string(), "1".to_string()]),
            _ => out.push(p.to_string()),
        }
        // `down_modules.{i}.2.{weight,bias}` / `up_modules.{i}.2.*`: insert `conv`
        if (top == "down_modules" || top == "up_modules") && i == 2 && *p == "2" && parts.len() == 4
        {
            out.push("conv".to_string());
        }
    }
    Some(out.join("."))
}

#[cfg(test)]
mod tests {
    use super::lerobot_to_dp_name as m;

    #[test]
    fn lerobot_names_map_to_dp_names() {
        assert_eq!(
            m("down_modules.0.0.conv1.block.0.weight").unwrap(),
            "down_modules.0.0.blocks.0.block.0.weight"
        );
        assert_eq!(
            m("up_modules.1.1.conv2.block.1.bias").unwrap(),
            "up_modules.1.1.blocks.1.block.1.bias"
        );
        assert_eq!(
            m("down_modules.1.2.weight").unwrap(),
            "down_modules.1.2.conv.weight"
        );
        assert_eq!(
            m("up_modules.0.2.bias").unwrap(),
            "up_modules.0.2.conv.bias"
        );
        assert_eq!(
            m("mid_modules.0.cond_encoder.1.weight").unwrap(),
            "mid_modules.0.cond_encoder.1.weight"
        );
        assert_eq!(
            m("down_modules.0.0.residual_conv.weight").unwrap(),
            "down_modules.0.0.residual_conv.weight"
        );
        assert_eq!(
            m("final_conv.0.block.0.weight").unwrap(),
            "final_conv.0.block.0.weight"
        );
        assert_eq!(
            m("diffusion_step_encoder.3.bias").unwrap(),
            "diffusion_step_encoder.3.bias"
        );
        assert_eq!(m("rgb_encoder.backbone.0.weight"), None);
    }
}
