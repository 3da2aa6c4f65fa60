//! The strict weight loader: named tensors into the variables of the same
//! name, every name, shape and dtype checked both ways before anything is
//! written.
use std::collections::{HashMap, HashSet};
use std::fmt;

use tch::nn::VarStore;
use tch::{Kind, Tensor};

use crate::NnError;

/// Items named in a report's message; the rest are counted.
const SHOWN: usize = 12;

/// What a load did, or (inside [`NnError::Weights`]) why it could not.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct LoadReport {
    /// Variables written: all of the target's on success, none on failure.
    pub loaded: usize,
    /// Source tensors the caller set aside as no weights (buffers,
    /// normalisers, test inputs), sorted.
    pub unused: Vec<String>,
    /// Variables the source lacks: `(name, the model's shape)`.
    pub missing: Vec<(String, Vec<i64>)>,
    /// Source tensors that are no variable: `(name, shape)`.
    pub unexpected: Vec<(String, Vec<i64>)>,
    /// `(name, the model's shape, the source's shape)`.
    pub mismatched: Vec<(String, Vec<i64>, Vec<i64>)>,
    /// `(name, the model's kind, the source's kind)` where the source's does
    /// not convert: floating-point kinds convert into each other, any other
    /// kind must be the same.
    pub wrong_kind: Vec<(String, Kind, Kind)>,
    /// How to fix the names (a prefix to strip or add), empty when none applies.
    pub hint: String,
}

impl LoadReport {
    /// Whether nothing is missing, unexpected, mis-shaped or of another kind.
    pub fn fits(&self) -> bool {
        self.missing.is_empty()
            && self.unexpected.is_empty()
            && self.mismatched.is_empty()
            && self.wrong_kind.is_empty()
    }

    /// The report with every tensor name passed through `f` (e.g. to the
    /// spelling of the file they came from).
    pub fn renamed(mut self, f: impl Fn(&str) -> String) -> Self {
        let f = &f;
        self.unused = self.unused.iter().map(|n| f(n)).collect();
        for (n, _) in self.missing.iter_mut().chain(self.unexpected.iter_mut()) {
            *n = f(n);
        }
        for (n, _, _) in &mut self.mismatched {
            *n = f(n);
        }
        for (n, _, _) in &mut self.wrong_kind {
            *n = f(n);
        }
        self
    }
}

impl fmt::Display for LoadReport {
    /// The problems, mis-shaped tensors first, at most [`SHOWN`] named.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut counts = Vec::new();
        for (n, what) in [
            (self.mismatched.len(), "of another shape"),
            (self.wrong_kind.len(), "of another dtype"),
            (self.missing.len(), "missing"),
            (self.unexpected.len(), "unexpected"),
        ] {
            if n > 0 {
                counts.push(format!("{n} {what}"));
            }
        }
        if counts.is_empty() {
            return write!(f, "{} tensors loaded", self.loaded);
        }
        let items: Vec<String> = self
            .mismatched
            .iter()
            .map(|(n, want, got)| format!("`{n}`: model {want:?}, weights {got:?}"))
            .chain(
                self.wrong_kind
                    .iter()
                    .map(|(n, want, got)| format!("`{n}`: model {want:?}, weights {got:?}")),
            )
            .chain(
                self.missing
                    .iter()
                    .map(|(n, s)| format!("`{n}` {s:?} is missing")),
            )
            .chain(
                self.unexpected
                    .iter()
                    .map(|(n, s)| format!("`{n}` {s:?} is not a variable of the model")),
            )
            .collect();
        write!(
            f,
            "{}: {}",
            counts.join(", "),
            items[..items.len().min(SHOWN)].join("; ")
        )?;
        if items.len() > SHOWN {
            write!(f, "; and {} more", items.len() - SHOWN)?;
        }
        if !self.hint.is_empty() {
            write!(f, " ({})", self.hint)?;
        }
        Ok(())
    }
}

fn is_float(k: Kind) -> bool {
    matches!(k, Kind::Half | Kind::BFloat16 | Kind::Float | Kind::Double)
}

/// A prefix that makes the names fit: the source has `p.name` for a missing
/// `name` (strip it), or `name` for a missing `p.name` (add it).
fn prefix_hint(missing: &[(String, Vec<i64>)], unexpected: &[(String, Vec<i64>)]) -> String {
    let Some((m, _)) = missing.first() else {
        return String::new();
    };
    let with_prefix = |long: &str, short: &str| -> Option<String> {
        long.strip_suffix(short)
            .filter(|p| p.ends_with('.'))
            .map(str::to_string)
    };
    for (u, _) in unexpected {
        if let Some(p) = with_prefix(u, m) {
            return format!("the weights have `{u}`: strip the prefix `{p}` (see `strip_prefix`)");
        }
        if let Some(p) = with_prefix(m, u) {
            return format!("the weights have `{u}`: they lack the prefix `{p}`");
        }
    }
    String::new()
}

/// Copies `source` into `targets` by name, strictly: every target needs a
/// source tensor of its shape and a convertible kind, and every source
/// tensor a target, except those for which `not_weight(name)` is true (they
/// are only listed in [`LoadReport::unused`]). Nothing is written unless
/// everything fits; tensors are converted to each target's kind and device.
///
/// # Errors
/// [`NnError::Weights`] with the report naming every problem, or
/// [`NnError::Torch`] when a copy fails.
pub fn load_tensors(
    targets: &[(String, Tensor)],
    source: &[(String, Tensor)],
    not_weight: impl Fn(&str) -> bool,
) -> Result<LoadReport, NnError> {
    let mut report = LoadReport::default();
    let mut by_name: HashMap<&str, &Tensor> = HashMap::new();
    for (n, t) in source {
        if not_weight(n) {
            report.unused.push(n.clone());
        } else {
            by_name.insert(n.as_str(), t);
        }
    }
    report.unused.sort();
    for (name, var) in targets {
        match by_name.get(name.as_str()) {
            None => report.missing.push((name.clone(), var.size())),
            Some(t) if t.size() != var.size() => {
                report.mismatched.push((name.clone(), var.size(), t.size()))
            }
            Some(t) if t.kind() != var.kind() && !(is_float(t.kind()) && is_float(var.kind())) => {
                report.wrong_kind.push((name.clone(), var.kind(), t.kind()))
            }
            Some(_) => {}
        }
    }
    let known: HashSet<&str> = targets.iter().map(|(n, _)| n.as_str()).collect();
    report.unexpected = source
        .iter()
        .filter(|(n, _)| by_name.contains_key(n.as_str()) && !known.contains(n.as_str()))
        .map(|(n, t)| (n.clone(), t.size()))
        .collect();
    report.missing.sort();
    report.unexpected.sort();
    report.mismatched.sort();
    report.wrong_kind.sort_by(|a, b| a.0.cmp(&b.0));
    if !report.fits() {
        report.hint = prefix_hint(&report.missing, &report.unexpected);
        return Err(NnError::Weights(Box::new(report)));
    }
    tch::no_grad(|| -> Result<(), NnError> {
        for (name, var) in targets {
            let src = by_name[name.as_str()];
            let mut v = var.shallow_clone();
            v.f_copy_(&src.f_to_kind(var.kind())?.f_to_device(var.device())?)?;
        }
        Ok(())
    })?;
    report.loaded = targets.len();
    Ok(report)
}

/// [`load_tensors`] into the variables of `vs` (e.g. a network's weights
/// under DP's PyTorch `state_dict` names).
pub fn load_strict(
    vs: &VarStore,
    source: &[(String, Tensor)],
    not_weight: impl Fn(&str) -> bool,
) -> Result<LoadReport, NnError> {
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    load_tensors(&vars, source, not_weight)
}

/// The tensors named `prefix.*`, with `prefix.` removed (shallow copies),
/// e.g. `model` of a DP policy `state_dict`.
pub fn strip_prefix(tensors: &[(String, Tensor)], prefix: &str) -> Vec<(String, Tensor)> {
    let p = format!("{prefix}.");
    tensors
        .iter()
        .filter_map(|(n, t)| {
            n.strip_prefix(&p)
                .map(|s| (s.to_string(), t.shallow_clone()))
        })
        .collect()
}

/// Number of scalar parameters in `vs` (PyTorch's `sum(p.numel() for p in parameters())`).
pub fn count_parameters(vs: &VarStore) -> usize {
    vs.variables().values().map(|t| t.numel()).sum()
}
