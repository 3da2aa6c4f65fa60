//! The plugin registry: every implementation of a trait is a named factory
//! that builds it from its TOML table. Built-in crates submit factories with
//! `inventory`; dynamic libraries add theirs through a [`Registrar`].
//!
//! The registry reaches a factory only through functions compiled on the
//! factory's own side of a library boundary ([`Calls`]), and hands it its
//! table as TOML text that side parses: a panic is caught by the runtime it
//! was raised in, and no `toml` value crosses (the two sides' `toml` may differ).
use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

use crate::guard::{guarded, Guarded};
use crate::{
    Dataset, Denoiser, EpisodeSampler, NoiseScheduler, PolicyDims, Result, RobotIo, Scheduler,
    StageOracle, TimestepSampler, VadfError, Vlm,
};

/// The trait a plugin implements; also the config word for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PluginKind {
    /// [`Denoiser`].
    Denoiser,
    /// [`NoiseScheduler`].
    NoiseScheduler,
    /// [`TimestepSampler`].
    TimestepSampler,
    /// [`EpisodeSampler`].
    EpisodeSampler,
    /// [`Vlm`].
    Vlm,
    /// [`StageOracle`].
    StageOracle,
    /// [`Scheduler`].
    Scheduler,
    /// [`RobotIo`].
    RobotIo,
    /// [`Dataset`].
    Dataset,
}

impl PluginKind {
    /// Every kind, in display order.
    pub const ALL: [PluginKind; 9] = [
        PluginKind::Denoiser,
        PluginKind::NoiseScheduler,
        PluginKind::TimestepSampler,
        PluginKind::EpisodeSampler,
        PluginKind::Vlm,
        PluginKind::StageOracle,
        PluginKind::Scheduler,
        PluginKind::RobotIo,
        PluginKind::Dataset,
    ];

    /// Lower-case name used in messages and `vadf plugins`.
    pub fn as_str(self) -> &'static str {
        match self {
            PluginKind::Denoiser => "denoiser",
            PluginKind::NoiseScheduler => "noise-scheduler",
            PluginKind::TimestepSampler => "timestep-sampler",
            PluginKind::EpisodeSampler => "episode-sampler",
            PluginKind::Vlm => "vlm",
            PluginKind::StageOracle => "stage-oracle",
            PluginKind::Scheduler => "scheduler",
            PluginKind::RobotIo => "robot",
            PluginKind::Dataset => "dataset",
        }
    }
}

impl fmt::Display for PluginKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What a factory gets besides its own table.
#[derive(Clone)]
pub struct BuildContext<'a> {
    /// The registry, so a plugin can build nested components (an oracle's VLM).
    pub registry: &'a Registry,
    /// Policy shapes.
    pub policy: PolicyDims,
    /// Torch device for networks.
    pub device: tch::Device,
    /// The config file (for messages); `<inline>` when there is none.
    pub file: PathBuf,
    /// Dotted key path of the table being built, e.g. `train.timestep_sampler`.
    pub key: String,
    /// Run seed.
    pub seed: u64,
}

impl<'a> BuildContext<'a> {
    /// Resolves a path from the config relative to the config file's folder.
    pub fn resolve_path(&self, p: impl AsRef<Path>) -> PathBuf {
        let p = p.as_ref();
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.file.parent().unwrap_or(Path::new(".")).join(p)
        }
    }

    /// Resolves a file path given at key `sub` and errors unless the file exists.
    pub fn existing_file(&self, sub: &str, p: impl AsRef<Path>) -> Result<PathBuf> {
        let path = self.resolve_path(p);
        if !path.is_file() {
            return Err(self.config_error(
                sub,
                format!(
                    "{} does not exist (paths are relative to the config file)",
                    path.display()
                ),
            ));
        }
        Ok(path)
    }

    /// The same context for a nested table `sub` (e.g. `oracle` → `oracle.vlm`).
    pub fn nested(&self, sub: &str) -> BuildContext<'a> {
        BuildContext {
            key: format!("{}.{sub}", self.key),
            ..self.clone()
        }
    }

    /// A config error at `self.key` + `sub` (sub may be empty).
    pub fn config_error(&self, sub: &str, message: impl Into<String>) -> VadfError {
        let key = if sub.is_empty() {
            self.key.clone()
        } else {
            format!("{}.{sub}", self.key)
        };
        VadfError::Config {
            file: self.file.clone(),
            key,
            message: message.into(),
        }
    }

    /// Errors unless `lo <= value <= hi`.
    pub fn check_range<T: PartialOrd + fmt::Display>(
        &self,
        sub: &str,
        value: T,
        lo: T,
        hi: T,
    ) -> Result<()> {
        if value < lo || value > hi {
            return Err(self.config_error(
                sub,
                format!("{value} is out of range; valid: {lo} ..= {hi}"),
            ));
        }
        Ok(())
    }

    /// Parses a plugin's table (the `kind` key removed) into its params
    /// struct; errors name the file and the full key path. Use
    /// `#[serde(deny_unknown_fields)]` on `P` so misspelt keys are caught.
    pub fn parse<P: DeserializeOwned>(&self, table: &toml::Table) -> Result<P> {
        let mut t = table.clone();
        t.remove("kind");
        let v = toml::Value::Table(t);
        serde_path_to_error::deserialize::<_, P>(v).map_err(|e| {
            let path = e.path().to_string();
            let sub = if path == "." { String::new() } else { path };
            self.config_error(&sub, e.into_inner().to_string())
        })
    }

    /// The `kind` of a component table.
    pub fn kind_of(&self, table: &toml::Table) -> Result<String> {
        match table.get("kind") {
            Some(toml::Value::String(s)) => Ok(s.clone()),
            Some(other) => Err(self.config_error(
                "kind",
                format!("expected a string, found {}", other.type_str()),
            )),
            None => Err(self.config_error(
                "kind",
                "missing; every component table names its plugin with `kind = \"...\"`",
            )),
        }
    }
}

macro_rules! constructors {
    ($($variant:ident => $tr:ident),* $(,)?) => {
        /// A factory function for one kind of plugin.
        #[derive(Clone, Copy)]
        pub enum Constructor {
            $(
                #[doc = concat!("Builds a [`", stringify!($tr), "`].")]
                $variant(fn(&BuildContext, &toml::Table) -> Result<Box<dyn $tr>>),
            )*
        }

        impl Constructor {
            /// The kind this constructor builds.
            pub fn kind(&self) -> PluginKind {
                match self { $(Constructor::$variant(_) => PluginKind::$variant,)* }
            }

            fn call(&self, ctx: &BuildContext, table: &toml::Table) -> Result<Built> {
                match self { $(Constructor::$variant(f) => f(ctx, table).map(Built::$variant),)* }
            }
        }

        /// What a [`Constructor`] built.
        enum Built {
            $($variant(Box<dyn $tr>),)*
        }

        impl Built {
            /// Wraps the object so each of its methods catches its panics.
            fn guarded(self, label: String) -> Built {
                match self {
                    $(Built::$variant(b) => Built::$variant(Box::new(Guarded::new(label, b))),)*
                }
            }
        }
    };
}

constructors! {
    Denoiser => Denoiser,
    NoiseScheduler => NoiseScheduler,
    TimestepSampler => TimestepSampler,
    EpisodeSampler => EpisodeSampler,
    Vlm => Vlm,
    StageOracle => StageOracle,
    Scheduler => Scheduler,
    RobotIo => RobotIo,
    Dataset => Dataset,
}

/// One registered plugin.
#[derive(Clone, Copy)]
pub struct PluginEntry {
    /// The name users write as `kind = "..."`.
    pub name: &'static str,
    /// One line for `vadf plugins`.
    pub description: &'static str,
    /// Checks the table without building anything heavy (no processes, no weights).
    pub validate: fn(&BuildContext, &toml::Table) -> Result<()>,
    /// Builds the component.
    pub build: Constructor,
}

impl PluginEntry {
    /// Kind of the plugin.
    pub fn kind(&self) -> PluginKind {
        self.build.kind()
    }
}

inventory::collect!(PluginEntry);

/// Where a registration came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Origin {
    /// Linked into the binary.
    Builtin,
    /// Added by a dynamic library.
    Library(PathBuf),
}

impl fmt::Display for Origin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Origin::Builtin => f.write_str("built-in"),
            Origin::Library(p) => write!(f, "{}", p.display()),
        }
    }
}

/// A registry entry and its origin.
#[derive(Clone)]
pub struct Registered {
    /// The factory. Call it through the [`Registry`], never directly: only
    /// the registry goes through the entry's own side of a library boundary.
    pub entry: PluginEntry,
    /// Where it came from.
    pub origin: Origin,
    calls: Calls,
}

impl Registered {
    /// `kind `name` (origin)`, for panic messages.
    fn label(&self) -> String {
        format!(
            "{} `{}` ({})",
            self.entry.kind(),
            self.entry.name,
            self.origin
        )
    }
}

/// How the registry calls an entry: function pointers taken by the code that
/// registered it, so they run that side's copy of vadf-api. Tables go as TOML text.
#[derive(Clone, Copy)]
struct Calls {
    validate: fn(&Registered, &BuildContext, &str) -> Result<()>,
    build: fn(&Registered, &BuildContext, &str) -> Result<Built>,
}

impl Calls {
    /// Entries linked into this binary: the factory's panics are caught.
    const LINKED: Calls = Calls {
        validate: validate_text,
        build: build_text,
    };
    /// Entries of a dynamic library (taken in its own copy, by [`Registrar::add`]):
    /// the objects built are wrapped in [`Guarded`] too.
    const LIBRARY: Calls = Calls {
        validate: validate_text,
        build: build_guarded,
    };
}

fn table_from_text(ctx: &BuildContext, text: &str) -> Result<toml::Table> {
    toml::from_str(text).map_err(|e| {
        ctx.config_error(
            "",
            format!("the table did not come through as TOML text: {e}"),
        )
    })
}

fn table_to_text(ctx: &BuildContext, table: &toml::Table) -> Result<String> {
    toml::to_string(table).map_err(|e| {
        ctx.config_error(
            "",
            format!("cannot hand this table to its plugin as TOML text: {e}"),
        )
    })
}

fn validate_text(r: &Registered, ctx: &BuildContext, text: &str) -> Result<()> {
    guarded(&r.label(), || {
        (r.entry.validate)(ctx, &table_from_text(ctx, text)?)
    })
}

fn build_text(r: &Registered, ctx: &BuildContext, text: &str) -> Result<Built> {
    guarded(&r.label(), || {
        r.entry.build.call(ctx, &table_from_text(ctx, text)?)
    })
}

fn build_guarded(r: &Registered, ctx: &BuildContext, text: &str) -> Result<Built> {
    build_text(r, ctx, text).map(|b| b.guarded(r.label()))
}

/// All plugins known to this process.
#[derive(Clone, Default)]
pub struct Registry {
    entries: Vec<Registered>,
}

impl Registry {
    /// An empty registry.
    pub fn empty() -> Self {
        Registry::default()
    }

    /// Every plugin linked into this binary.
    pub fn with_builtins() -> Result<Self> {
        let mut r = Registry::empty();
        for e in inventory::iter::<PluginEntry> {
            r.add(*e, Origin::Builtin)?;
        }
        Ok(r)
    }

    /// Adds one plugin linked into this binary; a second plugin of the same
    /// kind and name is an error.
    pub fn add(&mut self, entry: PluginEntry, origin: Origin) -> Result<()> {
        self.check_new(&entry, &origin, &[])?;
        self.entries.push(Registered {
            entry,
            origin,
            calls: Calls::LINKED,
        });
        Ok(())
    }

    /// Adds every plugin a dynamic library registered, or none: the first
    /// one whose kind and name is taken (by a registered plugin or an earlier
    /// one of the same library) refuses the library. Returns `(kind, name)` of each.
    pub fn add_library(
        &mut self,
        registrar: Registrar,
        origin: Origin,
    ) -> Result<Vec<(PluginKind, &'static str)>> {
        let mut new: Vec<Registered> = Vec::new();
        for (entry, calls) in registrar.entries {
            self.check_new(&entry, &origin, &new)?;
            new.push(Registered {
                entry,
                origin: origin.clone(),
                calls,
            });
        }
        let added = new.iter().map(|r| (r.entry.kind(), r.entry.name)).collect();
        self.entries.extend(new);
        Ok(added)
    }

    /// Errors if `entry`'s kind and name is registered already or in `pending`.
    fn check_new(
        &self,
        entry: &PluginEntry,
        origin: &Origin,
        pending: &[Registered],
    ) -> Result<()> {
        let taken = self
            .entries
            .iter()
            .chain(pending)
            .find(|r| r.entry.kind() == entry.kind() && r.entry.name == entry.name);
        match taken {
            Some(prev) => Err(VadfError::DuplicatePlugin {
                kind: entry.kind().to_string(),
                name: entry.name.to_string(),
                first: prev.origin.to_string(),
                second: origin.to_string(),
            }),
            None => Ok(()),
        }
    }

    /// The plugin of `kind` called `name`.
    pub fn get(&self, kind: PluginKind, name: &str) -> Option<&Registered> {
        self.entries
            .iter()
            .find(|r| r.entry.kind() == kind && r.entry.name == name)
    }

    /// All registrations, sorted by kind then name.
    pub fn list(&self) -> Vec<&Registered> {
        let mut v: Vec<&Registered> = self.entries.iter().collect();
        v.sort_by(|a, b| (a.entry.kind(), a.entry.name).cmp(&(b.entry.kind(), b.entry.name)));
        v
    }

    /// Names registered for `kind`, sorted.
    pub fn names(&self, kind: PluginKind) -> Vec<&'static str> {
        let mut v: Vec<&'static str> = self
            .entries
            .iter()
            .filter(|r| r.entry.kind() == kind)
            .map(|r| r.entry.name)
            .collect();
        v.sort_unstable();
        v
    }

    /// Looks up the table's `kind` among plugins of `kind`, or errors with the valid choices.
    pub fn resolve(
        &self,
        ctx: &BuildContext,
        kind: PluginKind,
        table: &toml::Table,
    ) -> Result<&Registered> {
        let name = ctx.kind_of(table)?;
        self.get(kind, &name)
            .ok_or_else(|| VadfError::UnknownPlugin {
                file: ctx.file.clone(),
                key: format!("{}.kind", ctx.key),
                kind: kind.to_string(),
                name,
                valid: {
                    let n = self.names(kind);
                    if n.is_empty() {
                        "(none registered)".into()
                    } else {
                        n.join(", ")
                    }
                },
            })
    }

    /// Validates a component table of `kind` without building it.
    pub fn validate(
        &self,
        ctx: &BuildContext,
        kind: PluginKind,
        table: &toml::Table,
    ) -> Result<()> {
        let r = self.resolve(ctx, kind, table)?;
        (r.calls.validate)(r, ctx, &table_to_text(ctx, table)?)
    }
}

macro_rules! builders {
    ($($fn_name:ident => $variant:ident : $tr:ident),* $(,)?) => {
        impl Registry {
            $(
                #[doc = concat!("Builds the [`", stringify!($tr), "`] a component table names.")]
                pub fn $fn_name(&self, ctx: &BuildContext, table: &toml::Table) -> Result<Box<dyn $tr>> {
                    let r = self.resolve(ctx, PluginKind::$variant, table)?;
                    match (r.calls.build)(r, ctx, &table_to_text(ctx, table)?)? {
                        Built::$variant(b) => Ok(b),
                        _ => unreachable!("an entry builds the kind it is registered as"),
                    }
                }
            )*
        }
    };
}

builders! {
    build_denoiser => Denoiser: Denoiser,
    build_noise_scheduler => NoiseScheduler: NoiseScheduler,
    build_timestep_sampler => TimestepSampler: TimestepSampler,
    build_episode_sampler => EpisodeSampler: EpisodeSampler,
    build_vlm => Vlm: Vlm,
    build_stage_oracle => StageOracle: StageOracle,
    build_scheduler => Scheduler: Scheduler,
    build_robot => RobotIo: RobotIo,
    build_dataset => Dataset: Dataset,
}

/// Validation for plugins whose only check is that the table parses into `P`.
pub fn validate_parse<P: DeserializeOwned>(ctx: &BuildContext, table: &toml::Table) -> Result<()> {
    ctx.parse::<P>(table).map(|_| ())
}

/// Handed to a dynamic library's register function; collects its plugins.
pub struct Registrar {
    entries: Vec<(PluginEntry, Calls)>,
}

impl Registrar {
    /// An empty registrar (the host makes one per library).
    pub fn new() -> Self {
        Registrar {
            entries: Vec::new(),
        }
    }

    /// Adds a plugin. Runs in the library, so the calls recorded for it are
    /// the library's own: its factory's panics are caught there, and every
    /// object it builds is wrapped in [`Guarded`].
    pub fn add(&mut self, entry: PluginEntry) {
        self.entries.push((entry, Calls::LIBRARY));
    }
}

impl Default for Registrar {
    fn default() -> Self {
        Registrar::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(name: &'static str) -> PluginEntry {
        PluginEntry {
            name,
            description: "test entry",
            validate: |_, _| Ok(()),
            build: Constructor::Scheduler(|ctx, _| Err(ctx.config_error("", "not built"))),
        }
    }

    #[test]
    fn a_library_registers_all_or_nothing() {
        let mut reg = Registry::empty();
        reg.add(entry("taken"), Origin::Builtin).unwrap();
        let lib = Origin::Library("/x/libdup.so".into());

        let mut r = Registrar::new();
        r.add(entry("fresh"));
        r.add(entry("taken"));
        let e = reg.add_library(r, lib.clone()).unwrap_err().to_string();
        assert_eq!(
            e,
            "duplicate scheduler plugin `taken`: first from built-in, again from /x/libdup.so"
        );
        assert_eq!(reg.names(PluginKind::Scheduler), ["taken"]);

        let mut r = Registrar::new();
        r.add(entry("twice"));
        r.add(entry("twice"));
        let e = reg.add_library(r, lib.clone()).unwrap_err().to_string();
        assert!(
            e.contains("first from /x/libdup.so, again from /x/libdup.so"),
            "{e}"
        );
        assert_eq!(reg.names(PluginKind::Scheduler), ["taken"]);

        let mut r = Registrar::new();
        r.add(entry("fresh"));
        r.add(entry("other"));
        let added = reg.add_library(r, lib).unwrap();
        assert_eq!(
            added,
            [
                (PluginKind::Scheduler, "fresh"),
                (PluginKind::Scheduler, "other")
            ]
        );
        assert_eq!(
            reg.names(PluginKind::Scheduler),
            ["fresh", "other", "taken"]
        );
    }
}
