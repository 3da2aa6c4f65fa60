//! The signature codec: a [`Prototype`] kept in a stage template's
//! `signature` as JSON text, `{"version": 3, "prototype": {...}}`, that only
//! this oracle reads.
use serde::{Deserialize, Serialize};
use vadf_api::OracleData;

use super::layout::Signal;
use super::prototype::Prototype;

/// The codec version written and read. Versions 1 and 2 were float lists in
/// table format 1, which the table loader refuses before this codec sees them.
const VERSION: u32 = 3;

/// The encoded form.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Encoded<P> {
    version: u32,
    prototype: P,
}

/// Just the version, read first so that another version is named as such.
#[derive(Deserialize)]
struct Version {
    version: u32,
}

impl Prototype {
    /// Encodes into a stage template's signature.
    pub fn to_signature(&self) -> std::result::Result<OracleData, String> {
        let e = Encoded {
            version: VERSION,
            prototype: self,
        };
        serde_json::to_string(&e)
            .map(OracleData::new)
            .map_err(|e| format!("cannot encode a stage prototype: {e}"))
    }

    /// Decodes [`Prototype::to_signature`]'s output; errors say what is wrong.
    pub fn from_signature(sig: &OracleData) -> std::result::Result<Self, String> {
        let bad = |e: serde_json::Error| format!("signature is not a trajectory prototype: {e}");
        let v: Version = serde_json::from_str(sig.as_str()).map_err(bad)?;
        if v.version != VERSION {
            return Err(format!(
                "signature version {} is not {VERSION}; re-plan the table with the trajectory oracle",
                v.version
            ));
        }
        let e: Encoded<Prototype> = serde_json::from_str(sig.as_str()).map_err(bad)?;
        check(&e.prototype)?;
        Ok(e.prototype)
    }
}

/// What a decoded prototype must satisfy to classify: a usable layout and
/// one weight, mean and positive standard deviation per column.
fn check(p: &Prototype) -> std::result::Result<(), String> {
    let l = &p.layout;
    if l.smooth == 0 {
        return Err("smooth is 0; it must be at least 1".into());
    }
    for s in &l.signals {
        match s {
            Signal::Dist { a, b, .. } if a.len() != b.len() || a.is_empty() => {
                return Err("dist points of different sizes".into())
            }
            Signal::SpeedOf(a) if a.is_empty() => {
                return Err("a speed point without coordinates".into())
            }
            _ => {}
        }
    }
    let n = l.n_cols();
    for (what, v) in [
        ("weights", &p.weights),
        ("means", &p.mean),
        ("stds", &p.std),
    ] {
        if v.len() != n {
            return Err(format!(
                "{} {what} but the layout gives {n} columns",
                v.len()
            ));
        }
    }
    if p.std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        return Err("a standard deviation is not positive".into());
    }
    Ok(())
}
