//! One TOML file composes a run. Component tables name their plugin with
//! `kind = "..."` and carry that plugin's parameters; everything is checked
//! up front with errors that name the file, the key path and the valid choices.
use std::path::{Path, PathBuf};

use serde::Deserialize;
use vadf_api::{BuildContext, PluginKind, PolicyDims, Registry};

use crate::allow::AllowList;
use crate::error::{Result, RuntimeError};

/// The top level of a run config. Component tables stay raw TOML until the
/// registry resolves their `kind`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Run name; outputs go to `runs/<name>/`, so it is one folder name
    /// (checked by [`check_name`]).
    #[serde(default = "default_name")]
    pub name: String,
    /// Seed of everything random in the run.
    #[serde(default)]
    pub seed: u64,
    /// Torch device: `cpu`, `cuda` or `cuda:N`.
    #[serde(default = "default_device")]
    pub device: String,
    /// The config file a stored (checkpoint) config was composed from:
    /// messages name it and relative paths resolve against its folder.
    #[serde(default)]
    pub source_file: Option<PathBuf>,
    /// Task instruction given to stage oracles.
    #[serde(default)]
    pub task: String,
    /// Policy shapes.
    pub policy: PolicyDims,
    /// `Denoiser` table.
    pub backbone: Option<toml::Table>,
    /// `NoiseScheduler` table.
    pub noise: Option<toml::Table>,
    /// Training options plus `timestep_sampler` and `episode_sampler` tables.
    pub train: Option<toml::Table>,
    /// `Dataset` table.
    pub dataset: Option<toml::Table>,
    /// `RobotIo` table.
    pub robot: Option<toml::Table>,
    /// `Scheduler` table (an HVTS scheduler nests its `oracle` table).
    pub scheduler: Option<toml::Table>,
    /// Evaluation options.
    pub eval: Option<toml::Table>,
    /// Dynamic plugin libraries.
    #[serde(default)]
    pub plugins: PluginsSection,
}

/// `[plugins]`: dynamic libraries to load before anything is resolved, each
/// only once the user allowed it ([`crate::allow`]).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PluginsSection {
    /// Paths of plugin libraries, relative to the config file.
    #[serde(default)]
    pub load: Vec<PathBuf>,
}

fn default_name() -> String {
    "run".into()
}

fn default_device() -> String {
    "cpu".into()
}

/// The component tables of a config and the plugin kind each holds.
pub const COMPONENTS: [(&str, PluginKind); 7] = [
    ("backbone", PluginKind::Denoiser),
    ("noise", PluginKind::NoiseScheduler),
    ("train.timestep_sampler", PluginKind::TimestepSampler),
    ("train.episode_sampler", PluginKind::EpisodeSampler),
    ("dataset", PluginKind::Dataset),
    ("robot", PluginKind::RobotIo),
    ("scheduler", PluginKind::Scheduler),
];

/// A parsed config with its registry: the built-ins, plus the libraries of
/// `[plugins] load` once [`Composition::load_plugins`] loaded them (opening
/// a config never loads one).
pub struct Composition {
    /// The config file.
    pub file: PathBuf,
    /// The config as written.
    pub source: String,
    /// Parsed top level.
    pub config: RunConfig,
    /// Plugins available to this run.
    pub registry: Registry,
    /// `[plugins] load`, resolved against the config's folder.
    pub libraries: Vec<PathBuf>,
    /// What [`Composition::load_plugins`] was given: a checkpoint's config
    /// composed for this run loads its libraries under the same allow list.
    pub allowed: AllowList,
    loaded: bool,
}

impl Composition {
    /// Reads and parses a config file; its plugin libraries are not loaded.
    pub fn load(file: &Path) -> Result<Self> {
        Self::load_with(file, &[])
    }

    /// [`Composition::load`] with `--set KEY=VALUE` overrides applied to the
    /// text first ([`crate::overrides`]).
    pub fn load_with(file: &Path, sets: &[String]) -> Result<Self> {
        let source = std::fs::read_to_string(file).map_err(|e| RuntimeError::io(file, e))?;
        Self::from_str(file, &crate::overrides::apply(file, &source, sets)?)
    }

    /// Parses a config given as text (`file` is used for messages and relative paths).
    pub fn from_str(file: &Path, source: &str) -> Result<Self> {
        let cfg_err = |key: String, message: String| RuntimeError::Config {
            file: file.to_path_buf(),
            key,
            message,
        };
        let value: toml::Table = toml::from_str(source).map_err(|e| {
            let msg = e.message().to_string();
            let at = e
                .span()
                .map(|s| {
                    let line = source[..s.start].matches('\n').count() + 1;
                    format!(" (line {line})")
                })
                .unwrap_or_default();
            cfg_err("<toml>".into(), format!("not valid TOML{at}: {msg}"))
        })?;
        let config: RunConfig = serde_path_to_error::deserialize(toml::Value::Table(value))
            .map_err(|e| {
                let path = e.path().to_string();
                cfg_err(
                    if path == "." {
                        "<top level>".into()
                    } else {
                        path
                    },
                    e.into_inner().to_string(),
                )
            })?;
        check_name(&config.name).map_err(|m| cfg_err("name".into(), m))?;
        let libraries = config
            .plugins
            .load
            .iter()
            .map(|lib| file.parent().unwrap_or(Path::new(".")).join(lib))
            .collect();
        let file = config
            .source_file
            .clone()
            .unwrap_or_else(|| file.to_path_buf());
        let comp = Composition {
            file,
            source: source.to_string(),
            config,
            registry: Registry::with_builtins()?,
            libraries,
            allowed: AllowList::none(),
            loaded: false,
        };
        comp.check_policy()?;
        Ok(comp)
    }

    /// Loads the `[plugins] load` libraries that `allow` allows; the first
    /// one it does not is refused, naming it and saying how to allow it.
    /// Loading twice is a no-op.
    pub fn load_plugins(&mut self, allow: &AllowList) -> Result<()> {
        if self.loaded {
            return Ok(());
        }
        for lib in &self.libraries {
            crate::dynamic::load_allowed(lib, &mut self.registry, allow, &self.file)?;
        }
        self.allowed = allow.clone();
        self.loaded = true;
        Ok(())
    }

    /// The `[plugins] load` libraries not loaded (yet): their kinds are unknown.
    pub fn unloaded_libraries(&self) -> &[PathBuf] {
        if self.loaded {
            &[]
        } else {
            &self.libraries
        }
    }

    /// A build context for the component at `key`.
    pub fn context(&self, key: &str) -> Result<BuildContext<'_>> {
        Ok(BuildContext {
            registry: &self.registry,
            policy: self.config.policy.clone(),
            device: self.device()?,
            file: self.file.clone(),
            key: key.into(),
            seed: self.config.seed,
        })
    }

    /// The torch device the config names.
    pub fn device(&self) -> Result<tch::Device> {
        parse_device(&self.config.device).ok_or_else(|| RuntimeError::Config {
            file: self.file.clone(),
            key: "device".into(),
            message: format!(
                "unknown device `{}`; valid: cpu, cuda, cuda:N",
                self.config.device
            ),
        })
    }

    /// The component table at a dotted key (`train.timestep_sampler`), if present.
    pub fn table(&self, key: &str) -> Option<&toml::Table> {
        let mut parts = key.split('.');
        let first = parts.next()?;
        let mut t = match first {
            "backbone" => self.config.backbone.as_ref(),
            "noise" => self.config.noise.as_ref(),
            "train" => self.config.train.as_ref(),
            "dataset" => self.config.dataset.as_ref(),
            "robot" => self.config.robot.as_ref(),
            "scheduler" => self.config.scheduler.as_ref(),
            "eval" => self.config.eval.as_ref(),
            _ => None,
        }?;
        for p in parts {
            t = t.get(p)?.as_table()?;
        }
        Some(t)
    }

    /// The component table at `key`, or an error saying it is required.
    pub fn require(&self, key: &str, what: &str) -> Result<&toml::Table> {
        self.table(key).ok_or_else(|| RuntimeError::Config {
            file: self.file.clone(),
            key: key.into(),
            message: format!("missing; {what} needs a `[{key}]` table with `kind = \"...\"`"),
        })
    }

    /// The options table at `key` parsed as `T` (its defaults when absent);
    /// errors name the file and the key path.
    pub fn section<T: serde::de::DeserializeOwned + Default>(&self, key: &str) -> Result<T> {
        match self.table(key) {
            None => Ok(T::default()),
            Some(t) => {
                serde_path_to_error::deserialize(toml::Value::Table(t.clone())).map_err(|e| {
                    RuntimeError::Config {
                        file: self.file.clone(),
                        key: format!("{key}.{}", e.path()),
                        message: e.into_inner().to_string(),
                    }
                })
            }
        }
    }

    fn check_policy(&self) -> Result<()> {
        let p = &self.config.policy;
        let err = |key: &str, message: String| RuntimeError::Config {
            file: self.file.clone(),
            key: format!("policy.{key}"),
            message,
        };
        if p.state_dim == 0 || p.action_dim == 0 {
            return Err(err(
                "state_dim",
                "state_dim and action_dim must be at least 1".into(),
            ));
        }
        if let Some(ix) = &p.state_indices {
            let mut sorted = ix.clone();
            sorted.sort_unstable();
            sorted.dedup();
            if ix.len() != p.state_dim || sorted.len() != ix.len() {
                return Err(err(
                    "state_indices",
                    format!(
                        "{ix:?}: {} distinct indices into the source's state, one per policy \
                         state entry (state_dim = {})",
                        p.state_dim, p.state_dim
                    ),
                ));
            }
        }
        if p.n_obs_steps == 0 || p.n_obs_steps > p.horizon {
            return Err(err(
                "n_obs_steps",
                format!(
                    "{} is out of range; valid: 1 ..= horizon ({})",
                    p.n_obs_steps, p.horizon
                ),
            ));
        }
        let max = p.max_action_steps();
        if p.n_action_steps == 0 || p.n_action_steps > max {
            return Err(err(
                "n_action_steps",
                format!(
                    "{} is out of range; valid: 1 ..= horizon - n_obs_steps + 1 = {max}",
                    p.n_action_steps
                ),
            ));
        }
        Ok(())
    }
}

/// A run name is one folder name under `runs/`: not empty, no `/` or `\\`,
/// not `.` or `..`, so `runs/<name>` cannot point anywhere else.
pub fn check_name(name: &str) -> std::result::Result<(), String> {
    let bad = name.is_empty()
        || name == "."
        || name == ".."
        || name.contains(['/', '\\', '\0'])
        || Path::new(name).is_absolute();
    if bad {
        return Err(format!(
            "`{name}` is not a run name: outputs go to runs/<name>, so it must be one \
             folder name (not empty, no `/` or `\\`, not `.` or `..`), e.g. name = \"pick-place-aln\""
        ));
    }
    Ok(())
}

/// Parses `cpu`, `cuda`, `cuda:N`.
pub fn parse_device(s: &str) -> Option<tch::Device> {
    match s {
        "cpu" => Some(tch::Device::Cpu),
        "cuda" => Some(tch::Device::Cuda(0)),
        _ => s.strip_prefix("cuda:")?.parse().ok().map(tch::Device::Cuda),
    }
}

/// Any `n_action_steps` in a scheduler table (a number or a `[min, max]`
/// range, at any depth) must fit the policy: at most `horizon - n_obs_steps + 1`.
pub fn check_action_steps(ctx: &BuildContext, table: &toml::Table, prefix: &str) -> Result<()> {
    let max = ctx.policy.max_action_steps() as i64;
    for (k, v) in table {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => check_action_steps(ctx, t, &key)?,
            _ if k == "n_action_steps" => {
                let values: Vec<i64> = match v {
                    toml::Value::Integer(i) => vec![*i],
                    toml::Value::Array(a) => a.iter().filter_map(|x| x.as_integer()).collect(),
                    _ => vec![],
                };
                if let Some(bad) = values.iter().find(|&&x| x < 1 || x > max) {
                    return Err(ctx.config_error(
                        &key,
                        format!(
                            "{bad} is out of range; valid: 1 ..= horizon - n_obs_steps + 1 = {max} (policy.horizon {}, policy.n_obs_steps {})",
                            ctx.policy.horizon, ctx.policy.n_obs_steps
                        ),
                    )
                    .into());
                }
            }
            _ => {}
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const POLICY: &str =
        "[policy]\nstate_dim = 3\naction_dim = 2\nhorizon = 8\nn_obs_steps = 2\nn_action_steps = 4\n";

    fn load(name: &str) -> Result<Composition> {
        let src = format!("name = {}\n{POLICY}", toml::Value::String(name.into()));
        Composition::from_str(Path::new("run.toml"), &src)
    }

    #[test]
    fn a_run_name_cannot_leave_runs() {
        for bad in ["", ".", "..", "../x", "a/b", "/tmp/x", "a\\b", "x/../.."] {
            let e = load(bad).err().expect(bad).to_string();
            assert!(
                e.starts_with("run.toml: `name`:") && e.contains("one folder name"),
                "{bad}: {e}"
            );
        }
        for good in ["demo", "pick-place.v2", "..x", "run 1"] {
            assert_eq!(load(good).unwrap().config.name, good);
        }
    }

    #[test]
    fn state_indices_must_be_distinct_and_one_per_state_entry() {
        let with = |ix: &str| {
            Composition::from_str(
                Path::new("run.toml"),
                &format!("{POLICY}state_indices = {ix}\n"),
            )
        };
        for bad in ["[0, 1]", "[0, 1, 1]", "[0, 1, 2, 3]"] {
            let e = with(bad).err().expect(bad).to_string();
            assert!(
                e.contains("`policy.state_indices`") && e.contains("distinct"),
                "{bad}: {e}"
            );
        }
        let ok = with("[4, 0, 1]").unwrap();
        assert_eq!(ok.config.policy.state_indices, Some(vec![4, 0, 1]));
        assert!(ok.config.policy.takes_source_state(5));
        assert!(!ok.config.policy.takes_source_state(4));
    }
}
