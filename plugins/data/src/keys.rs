//! Which array/feature (and which of its columns) goes into the per-step vector.
use serde::{Deserialize, Serialize};

/// One key of a per-step vector: an array (zarr) or feature (LeRobot) name,
/// optionally restricted to a range of its per-step columns. A step's value is
/// flattened first (`keypoint` `[T, 9, 2]` gives 18 columns per step).
///
/// In TOML either a string, with an optional Python-style slice suffix
/// (`"state"`, `"state[:2]"`, `"state[2:5]"`, `"state[-1:]"`, `"state[3]"`),
/// or a table `{ key = "state", columns = [0, 2] }` (half-open range).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "KeySpecRepr", into = "KeySpecRepr")]
pub struct KeySpec {
    /// Array or feature name.
    pub key: String,
    /// Half-open column range `[start, end)`; negative values count from the end; `None` = all.
    pub start: Option<i64>,
    /// End of the column range (exclusive).
    pub end: Option<i64>,
}

#[derive(Deserialize, Serialize)]
#[serde(untagged)]
enum KeySpecRepr {
    Text(String),
    Table(KeyTable),
}

#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct KeyTable {
    key: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    columns: Option<[i64; 2]>,
}

impl TryFrom<KeySpecRepr> for KeySpec {
    type Error = String;
    fn try_from(r: KeySpecRepr) -> Result<Self, String> {
        match r {
            KeySpecRepr::Text(s) => KeySpec::parse(&s),
            KeySpecRepr::Table(t) => {
                if t.key.is_empty() {
                    return Err("empty key".into());
                }
                Ok(KeySpec {
                    key: t.key,
                    start: t.columns.map(|c| c[0]),
                    end: t.columns.map(|c| c[1]),
                })
            }
        }
    }
}

impl From<KeySpec> for KeySpecRepr {
    fn from(k: KeySpec) -> Self {
        KeySpecRepr::Text(k.to_string())
    }
}

impl std::fmt::Display for KeySpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.key)?;
        if self.start.is_some() || self.end.is_some() {
            let s = self.start.map(|v| v.to_string()).unwrap_or_default();
            let e = self.end.map(|v| v.to_string()).unwrap_or_default();
            write!(f, "[{s}:{e}]")?;
        }
        Ok(())
    }
}

impl KeySpec {
    /// The whole of `key`.
    pub fn all(key: impl Into<String>) -> Self {
        KeySpec {
            key: key.into(),
            start: None,
            end: None,
        }
    }

    /// Parses `name`, `name[a:b]`, `name[:b]`, `name[a:]` or `name[i]`.
    pub fn parse(s: &str) -> Result<Self, String> {
        let bad = || {
            format!("`{s}`: expected `name`, `name[start:end]` or `name[index]` (integers, may be negative)")
        };
        let Some(open) = s.find('[').filter(|_| s.ends_with(']')) else {
            if s.is_empty() || s.contains(['[', ']']) {
                return Err(bad());
            }
            return Ok(KeySpec::all(s));
        };
        let key = &s[..open];
        let inner = &s[open + 1..s.len() - 1];
        if key.is_empty() {
            return Err(bad());
        }
        let num = |t: &str| -> Result<Option<i64>, String> {
            let t = t.trim();
            if t.is_empty() {
                Ok(None)
            } else {
                t.parse::<i64>().map(Some).map_err(|_| bad())
            }
        };
        let (start, end) = match inner.split_once(':') {
            Some((a, b)) => (num(a)?, num(b)?),
            None => {
                let i = num(inner)?.ok_or_else(bad)?;
                (Some(i), Some(if i == -1 { i64::MAX } else { i + 1 }))
            }
        };
        Ok(KeySpec {
            key: key.to_string(),
            start,
            end,
        })
    }

    /// Resolves the column range against a per-step width `dim`.
    pub fn range(&self, dim: usize) -> Result<std::ops::Range<usize>, String> {
        let d = dim as i64;
        let fix = |v: i64| if v < 0 { (d + v).max(0) } else { v.min(d) };
        let a = self.start.map(fix).unwrap_or(0);
        let b = self
            .end
            .map(|v| if v == i64::MAX { d } else { fix(v) })
            .unwrap_or(d);
        if a >= b {
            return Err(format!(
                "column range of `{self}` is empty for {dim} columns per step"
            ));
        }
        if let Some(s) = self.start {
            if s >= d || s < -d {
                return Err(format!(
                    "`{self}`: column {s} is out of range for {dim} columns per step"
                ));
            }
        }
        Ok(a as usize..b as usize)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_slices() {
        let k = KeySpec::parse("state[:2]").unwrap();
        assert_eq!((k.key.as_str(), k.start, k.end), ("state", None, Some(2)));
        assert_eq!(k.range(5).unwrap(), 0..2);
        assert_eq!(KeySpec::parse("state[2:]").unwrap().range(5).unwrap(), 2..5);
        assert_eq!(
            KeySpec::parse("state[-2:]").unwrap().range(5).unwrap(),
            3..5
        );
        assert_eq!(KeySpec::parse("state[3]").unwrap().range(5).unwrap(), 3..4);
        assert_eq!(KeySpec::parse("state[-1]").unwrap().range(5).unwrap(), 4..5);
        assert_eq!(
            KeySpec::parse("observation.state")
                .unwrap()
                .range(2)
                .unwrap(),
            0..2
        );
        assert!(KeySpec::parse("state[a:2]").is_err());
        assert!(KeySpec::parse("state[").is_err());
        assert!(KeySpec::parse("[1:2]").is_err());
        assert!(KeySpec::parse("state[4:2]").unwrap().range(5).is_err());
        assert!(KeySpec::parse("state[7]").unwrap().range(5).is_err());
    }

    #[test]
    fn toml_forms() {
        #[derive(Deserialize)]
        struct T {
            k: Vec<KeySpec>,
        }
        let t: T =
            toml::from_str(r#"k = ["keypoint", "state[:2]", { key = "state", columns = [2, 4] }]"#)
                .unwrap();
        assert_eq!(t.k[0], KeySpec::all("keypoint"));
        assert_eq!(t.k[1].range(5).unwrap(), 0..2);
        assert_eq!(t.k[2].range(5).unwrap(), 2..4);
        assert!(toml::from_str::<T>(r#"k = [{ key = "s", cols = [0, 1] }]"#).is_err());
    }
}
