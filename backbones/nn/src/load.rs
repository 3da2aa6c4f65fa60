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
