//! The arms `vadf bench aln` compares, all defined here: a timestep sampler
//! ([`TIMESTEP_ARMS`]) × an episode sampler (`uniform`, or `aln-reweight`
//! for the arms named `<timestep>+rw`). Two runs of the same seed differ only
//! in these two tables.
use serde::{Deserialize, Serialize};
use vadf_api::{PluginKind, Registry, Result, VadfError};

/// The timestep-sampler arms: `uniform` (Diffusion Policy), `importance`
/// (static q*(k)), `min-snr`, `kim`, ALN with the paper's λ = 10 and batch
/// reduction `mean` (the paper) or `sum`, and ALN (`mean`) at the λ the
/// sweep chose.
pub const TIMESTEP_ARMS: [&str; 7] = [
    "uniform",
    "importance",
    "min-snr",
    "kim",
    "aln-mean",
    "aln-sum",
    "aln-best",
];

/// Suffix of an arm trained with `aln-reweight` instead of `uniform` episodes.
pub const REWEIGHT: &str = "+rw";

/// The paper's entropy coefficient λ.
pub const PAPER_LAMBDA: f64 = 10.0;

/// The arm every other arm is compared with.
pub const BASELINE: &str = "uniform";

/// Every arm: each timestep arm without, then with re-weighting.
pub fn all_arms() -> Vec<String> {
    TIMESTEP_ARMS
        .iter()
        .map(|t| t.to_string())
        .chain(TIMESTEP_ARMS.iter().map(|t| format!("{t}{REWEIGHT}")))
        .collect()
}

/// One arm: its name and its two sampler tables.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Arm {
    /// E.g. `aln-mean+rw`.
    pub name: String,
    /// `[train.timestep_sampler]`.
    pub timestep: toml::Table,
    /// `[train.episode_sampler]`.
    pub episode: toml::Table,
}

impl Arm {
    /// The two plugin names, `(timestep, episode)`.
    pub fn kinds(&self) -> (String, String) {
        let k = |t: &toml::Table| {
            t.get("kind")
                .and_then(|k| k.as_str())
                .unwrap_or("?")
                .to_string()
        };
        (k(&self.timestep), k(&self.episode))
    }

    /// Whether `other` trains exactly as this arm does (its runs can be reused).
    pub fn same_training(&self, other: &Arm) -> bool {
        self.timestep == other.timestep && self.episode == other.episode
    }

    /// Refuses an arm whose plugins this build does not register, naming them.
    pub fn check_registered(&self, registry: &Registry) -> Result<()> {
        let (ts, es) = self.kinds();
        for (kind, name) in [
            (PluginKind::TimestepSampler, ts),
            (PluginKind::EpisodeSampler, es),
        ] {
            if registry.get(kind, &name).is_none() {
                return Err(VadfError::invalid(
                    format!("arm `{}`", self.name),
                    format!(
                        "needs the {kind} plugin `{name}`, which this build does not register \
                         (registered: {}); leave the arm out with --arms",
                        registry.names(kind).join(", ")
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// What the arms are built from: the config's K, `[noise]` and its own ALN
/// and re-weighting tables (their other keys, e.g. warm-up, are kept).
#[derive(Debug, Clone)]
pub struct ArmBase {
    k: i64,
    noise: toml::Table,
    aln: toml::Table,
    reweight: toml::Table,
}

/// `[table] key` of a parsed config.
fn sub<'a>(t: &'a toml::Table, path: &[&str]) -> Option<&'a toml::Table> {
    path.iter()
        .try_fold(t, |t, k| t.get(*k).and_then(|v| v.as_table()))
}

/// A copy of `t` when its `kind` is `kind`, else `{ kind }`.
fn table_of_kind(t: Option<&toml::Table>, kind: &str) -> toml::Table {
    match t {
        Some(t) if t.get("kind").and_then(|k| k.as_str()) == Some(kind) => t.clone(),
        _ => toml::Table::from_iter([("kind".to_string(), toml::Value::from(kind))]),
    }
}

impl ArmBase {
    /// From a parsed run config.
    pub fn of(config: &toml::Table) -> Self {
        let noise = sub(config, &["noise"]).cloned().unwrap_or_default();
        let k = noise
            .get("num_train_timesteps")
            .and_then(|v| v.as_integer())
            .unwrap_or(100);
        ArmBase {
            k,
            aln: table_of_kind(sub(config, &["train", "timestep_sampler"]), "aln"),
            reweight: table_of_kind(sub(config, &["train", "episode_sampler"]), "aln-reweight"),
            noise,
        }
    }

    /// `{ kind, num_train_timesteps = K }`.
    fn sized(&self, kind: &str) -> toml::Table {
        let mut t = toml::Table::new();
        t.insert("kind".into(), kind.into());
        t.insert("num_train_timesteps".into(), self.k.into());
        t
    }

    /// `kind` sized to K with the noise's β schedule keys (and, when
    /// `prediction`, its prediction type).
    fn scheduled(&self, kind: &str, prediction: bool) -> toml::Table {
        let mut t = self.sized(kind);
        let mut keys = vec!["beta_schedule", "beta_start", "beta_end"];
        if prediction {
            keys.push("prediction_type");
        }
        for key in keys {
            if let Some(v) = self.noise.get(key) {
                t.insert(key.into(), v.clone());
            }
        }
        t
    }

    /// The config's ALN table with `reduction` and λ set.
    pub fn aln(&self, reduction: &str, lambda: f64) -> toml::Table {
        let mut t = self.aln.clone();
        t.insert("num_train_timesteps".into(), self.k.into());
        t.insert("reduction".into(), reduction.into());
        t.insert("entropy_coef".into(), lambda.into());
        t
    }

    /// The arm called `name`; `aln-best` needs the sweep's λ.
    pub fn arm(&self, name: &str, best_lambda: Option<f64>) -> Result<Arm> {
        let (ts, rw) = match name.strip_suffix(REWEIGHT) {
            Some(t) => (t, true),
            None => (name, false),
        };
        let timestep = match ts {
            "uniform" => self.sized("uniform"),
            "importance" => self.scheduled("importance", false),
            "min-snr" => self.scheduled("min-snr", true),
            "kim" => self.sized("kim"),
            "aln-mean" => self.aln("mean", PAPER_LAMBDA),
            "aln-sum" => self.aln("sum", PAPER_LAMBDA),
            "aln-best" => self.aln(
                "mean",
                best_lambda.ok_or_else(|| {
                    VadfError::invalid("arm `aln-best`", "needs the λ sweep (give --lambdas)")
                })?,
            ),
            other => {
                return Err(VadfError::invalid(
                    "--arms",
                    format!(
                        "unknown arm `{other}`; valid: {} (each also with `{REWEIGHT}`)",
                        TIMESTEP_ARMS.join(", ")
                    ),
                ))
            }
        };
        let episode = if rw {
            self.reweight.clone()
        } else {
            table_of_kind(None, "uniform")
        };
        Ok(Arm {
            name: name.to_string(),
            timestep,
            episode,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SRC: &str = "[noise]\nkind = \"ddpm\"\nnum_train_timesteps = 50\n\
        beta_schedule = \"linear\"\nprediction_type = \"epsilon\"\n\
        [train.timestep_sampler]\nkind = \"aln\"\nwarmup_steps = 7\n\
        [train.episode_sampler]\nkind = \"aln-reweight\"\nalpha_max = 0.2\n";

    fn base() -> ArmBase {
        ArmBase::of(&toml::from_str(SRC).unwrap())
    }

    #[test]
    fn every_arm_has_its_samplers() {
        let b = base();
        let arms: Vec<Arm> = all_arms()
            .iter()
            .map(|n| b.arm(n, Some(0.1)).unwrap())
            .collect();
        assert_eq!(arms.len(), 14);
        let kinds: Vec<(String, String)> = arms.iter().map(Arm::kinds).collect();
        assert_eq!(kinds[0], ("uniform".into(), "uniform".into()));
        assert_eq!(kinds[13], ("aln".into(), "aln-reweight".into()));
        for a in &arms {
            assert_eq!(a.timestep["num_train_timesteps"].as_integer(), Some(50));
        }
        let aln_sum = &arms[5].timestep;
        assert_eq!(aln_sum["reduction"].as_str(), Some("sum"));
        assert_eq!(aln_sum["entropy_coef"].as_float(), Some(10.0));
        assert_eq!(
            aln_sum["warmup_steps"].as_integer(),
            Some(7),
            "config keys kept"
        );
        assert_eq!(arms[6].timestep["entropy_coef"].as_float(), Some(0.1));
        assert_eq!(arms[2].timestep["beta_schedule"].as_str(), Some("linear"));
        assert_eq!(
            arms[2].timestep["prediction_type"].as_str(),
            Some("epsilon")
        );
        assert!(!arms[1].timestep.contains_key("prediction_type"));
        assert_eq!(arms[7].episode["alpha_max"].as_float(), Some(0.2));
        // aln-best at λ = 10 trains as aln-mean
        assert!(b
            .arm("aln-best", Some(10.0))
            .unwrap()
            .same_training(&arms[4]));
        assert!(!arms[4].same_training(&arms[5]));
    }

    #[test]
    fn bad_arms_are_named() {
        let b = base();
        let e = b.arm("fancy+rw", None).unwrap_err().to_string();
        assert!(
            e.contains("unknown arm `fancy`") && e.contains("min-snr"),
            "{e}"
        );
        let e = b.arm("aln-best", None).unwrap_err().to_string();
        assert!(e.contains("aln-best") && e.contains("--lambdas"), "{e}");
        let mut r = Registry::empty();
        let arm = b.arm("kim", None).unwrap();
        let e = arm.check_registered(&r).unwrap_err().to_string();
        assert!(e.contains("arm `kim`") && e.contains("plugin `kim`"), "{e}");
        r = Registry::with_builtins().unwrap();
        b.arm("uniform+rw", None)
            .unwrap()
            .check_registered(&r)
            .unwrap();
    }
}
