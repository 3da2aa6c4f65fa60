//! `--set KEY=VALUE`: command-line overrides of a config, as hydra and
//! draccus users expect. KEY is a dotted path (`train.batch_size`,
//! `eval.variants.0.label`: a number indexes an array), VALUE a TOML value
//! (`64`, `1e-4`, `true`, `[16, 32]`, `"ddim"`, `{ kind = "ddim" }`) or, when
//! it is not one, a bare string (`--set noise.kind=ddim`). Missing tables are
//! created. The overridden text is what the config's schema then checks
//! (a wrong type or unknown key is an error naming its path) and what runs
//! store as their resolved config.
use std::path::Path;

use crate::error::{Result, RuntimeError};

/// `source` (the config `file`'s text) with every `KEY=VALUE` of `sets` applied in order.
pub fn apply(file: &Path, source: &str, sets: &[String]) -> Result<String> {
    if sets.is_empty() {
        return Ok(source.to_string());
    }
    let mut root: toml::Table = toml::from_str(source).map_err(|e| RuntimeError::Config {
        file: file.to_path_buf(),
        key: "(file)".into(),
        message: format!("not valid TOML, so --set cannot apply: {}", e.message()),
    })?;
    for set in sets {
        apply_one(&mut root, set).map_err(|message| RuntimeError::Config {
            file: file.to_path_buf(),
            key: format!("--set {set}"),
            message,
        })?;
    }
    toml::to_string(&root).map_err(|e| RuntimeError::invalid("config", e.to_string()))
}

fn apply_one(root: &mut toml::Table, set: &str) -> std::result::Result<(), String> {
    let (key, value) = set
        .split_once('=')
        .ok_or("expected KEY=VALUE, e.g. --set train.batch_size=64")?;
    let path: Vec<&str> = key.trim().split('.').collect();
    if path.iter().any(|s| s.trim().is_empty()) {
        return Err(format!(
            "`{key}` has an empty segment; write a dotted path such as train.lr"
        ));
    }
    let value = parse_value(value.trim());
    let (last, parents) = path
        .split_last()
        .expect("split yields one segment at least");
    let mut here = Slot::Table(root);
    let mut walked = Vec::new();
    for seg in parents {
        walked.push(*seg);
        here = here.child(seg, &walked.join("."))?;
    }
    here.set(last, value, key.trim())
}

/// A TOML value, else the text as a string.
fn parse_value(text: &str) -> toml::Value {
    toml::from_str::<toml::Table>(&format!("v = {text}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(text.to_string()))
}

/// Where the walk down the key path is: a table or an array.
enum Slot<'a> {
    Table(&'a mut toml::Table),
    Array(&'a mut Vec<toml::Value>),
}

impl<'a> Slot<'a> {
    /// The table or array under `seg` (a missing table is created); `at`: the path so far.
    fn child(self, seg: &str, at: &str) -> std::result::Result<Slot<'a>, String> {
        let v = match self {
            Slot::Table(t) => t
                .entry(seg)
                .or_insert_with(|| toml::Value::Table(toml::Table::new())),
            Slot::Array(a) => index(a, seg, at)?,
        };
        match v {
            toml::Value::Table(t) => Ok(Slot::Table(t)),
            toml::Value::Array(a) => Ok(Slot::Array(a)),
            other => Err(format!(
                "`{at}` holds a value ({}), not a table: it has no keys to set",
                other.type_str()
            )),
        }
    }

    fn set(self, seg: &str, value: toml::Value, key: &str) -> std::result::Result<(), String> {
        match self {
            Slot::Table(t) => {
                t.insert(seg.to_string(), value);
            }
            Slot::Array(a) => *index(a, seg, key)? = value,
        }
        Ok(())
    }
}

fn index<'a>(
    a: &'a mut [toml::Value],
    seg: &str,
    at: &str,
) -> std::result::Result<&'a mut toml::Value, String> {
    let n = a.len();
    let i: usize = seg.parse().map_err(|_| {
        format!(
            "`{at}` is an array: index it with a number (0 ..= {})",
            n.saturating_sub(1)
        )
    })?;
    a.get_mut(i)
        .ok_or_else(|| format!("`{at}`: index {i} is past the array's {n} entries"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(src: &str, sets: &[&str]) -> std::result::Result<toml::Table, String> {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        apply(Path::new("run.toml"), src, &sets)
            .map(|t| toml::from_str(&t).unwrap())
            .map_err(|e| e.to_string())
    }

    #[test]
    fn values_are_typed_paths_nest_and_arrays_index() {
        let src = "[train]\nsteps = 10\n[[eval.variants]]\nlabel = \"a\"\n";
        let t = set(
            src,
            &[
                "train.steps=20",
                "train.lr=1e-4",
                "backbone.down_dims=[16, 32]",
                "noise.kind=ddim",
                "eval.variants.0.label=\"b\"",
                "train.ema.enabled=false",
            ],
        )
        .unwrap();
        assert_eq!(t["train"]["steps"].as_integer(), Some(20));
        assert_eq!(t["train"]["lr"].as_float(), Some(1e-4));
        assert_eq!(t["backbone"]["down_dims"].as_array().unwrap().len(), 2);
        assert_eq!(t["noise"]["kind"].as_str(), Some("ddim"));
        assert_eq!(t["eval"]["variants"][0]["label"].as_str(), Some("b"));
        assert_eq!(t["train"]["ema"]["enabled"].as_bool(), Some(false));
    }

    #[test]
    fn bad_overrides_name_themselves() {
        let src = "[train]\nsteps = 10\n[[eval.variants]]\nlabel = \"a\"\n";
        for (bad, want) in [
            ("train.steps", "expected KEY=VALUE"),
            ("train..lr=1", "empty segment"),
            (
                "train.steps.x=1",
                "`train.steps` holds a value (integer), not a table",
            ),
            ("eval.variants.x.label=1", "index it with a number"),
            (
                "eval.variants.3.label=1",
                "index 3 is past the array's 1 entries",
            ),
        ] {
            let e = set(src, &[bad]).unwrap_err();
            assert!(
                e.contains(&format!("--set {bad}")) && e.contains(want),
                "{bad}: {e}"
            );
        }
    }
}
