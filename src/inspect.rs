//! `vadf inspect`: look inside a configured model.
use std::collections::BTreeMap;

use vadf_api::Result;

use crate::Composition;

/// Parameter count of the configured backbone: total and per top-level module.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamCount {
    /// Backbone plugin name.
    pub backbone: String,
    /// Total trainable parameters.
    pub total: i64,
    /// Parameters per top-level module name.
    pub by_module: BTreeMap<String, i64>,
}

/// Builds the backbone of a config and counts its parameters.
pub fn param_count(comp: &Composition) -> Result<ParamCount> {
    let table = comp.require("backbone", "`vadf inspect params`")?;
    let ctx = comp.context("backbone")?;
    let denoiser = comp.registry.build_denoiser(&ctx, table)?;
    let mut by_module = BTreeMap::new();
    let mut total = 0;
    for (name, t) in denoiser.var_store().variables() {
        let n: i64 = t.size().iter().product();
        total += n;
        let top = name
            .split(['.', '|', '/'])
            .next()
            .unwrap_or(&name)
            .to_string();
        *by_module.entry(top).or_insert(0) += n;
    }
    Ok(ParamCount {
        backbone: ctx.kind_of(table)?,
        total,
        by_module,
    })
}

/// Formats a count with thousands separators (65,783,298).
pub fn thousands(n: i64) -> String {
    let s = n.abs().to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i) % 3 == 0 {
            out.push(',');
        }
        out.push(c);
    }
    if n < 0 {
        format!("-{out}")
    } else {
        out
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn thousands_groups_digits() {
        assert_eq!(super::thousands(65783298), "65,783,298");
        assert_eq!(super::thousands(999), "999");
        assert_eq!(super::thousands(1000), "1,000");
    }
}
