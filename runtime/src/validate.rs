//! `vadf validate`: every component table of a config checked (kinds
//! resolve, parameters parse, ranges hold) without building anything heavy
//! and without loading plugin libraries: a kind that may come from one of
//! the config's libraries is reported as not checked.
use vadf_api::{PluginKind, VadfError};

use crate::config::{check_action_steps, Composition, COMPONENTS};
use crate::error::{Result, RuntimeError};

/// How a line of [`Composition::validate`] starts for a part not checked.
pub const NOT_CHECKED: &str = "not checked: ";

impl Composition {
    /// Checks every component table present (kinds resolve, parameters parse,
    /// ranges hold) without building anything heavy. Returns one line per
    /// part checked (or left unchecked, with why).
    pub fn validate(&self) -> Result<Vec<String>> {
        let mut checked = Vec::new();
        for lib in self.unloaded_libraries() {
            checked.push(format!(
                "{NOT_CHECKED}plugins: {} not loaded (validation never loads a library)",
                lib.display()
            ));
        }
        if let Some(train) = &self.config.train {
            for (k, v) in train {
                if matches!(k.as_str(), "timestep_sampler" | "episode_sampler") && !v.is_table() {
                    return Err(RuntimeError::Config {
                        file: self.file.clone(),
                        key: format!("train.{k}"),
                        message: format!(
                            "expected a table with `kind = \"...\"`, found {}",
                            v.type_str()
                        ),
                    });
                }
            }
        }
        for (key, kind) in COMPONENTS {
            if let Some(table) = self.table(key) {
                let ctx = self.context(key)?;
                if kind == PluginKind::Scheduler {
                    check_action_steps(&ctx, table, "")?;
                }
                let line = format!("{key}: {} `{}`", kind, ctx.kind_of(table)?);
                checked.push(
                    self.unless_unloaded(line, || {
                        Ok(self.registry.validate(&ctx, kind, table)?)
                    })?,
                );
            }
        }
        if self.config.train.is_some() {
            crate::train::train_options(self)?;
            checked.push("train: options".into());
        }
        if self.config.eval.is_some() {
            checked.push(
                self.unless_unloaded("eval: options and variants".into(), || {
                    crate::eval::eval_options(self).map(|_| ())
                })?,
            );
        }
        self.device()?;
        Ok(checked)
    }

    /// `line` when `check` passes; when it fails on an unknown kind while
    /// the config has libraries not loaded, a line saying it was not checked.
    fn unless_unloaded(&self, line: String, check: impl FnOnce() -> Result<()>) -> Result<String> {
        match check() {
            Ok(()) => Ok(line),
            Err(RuntimeError::Api(e @ VadfError::UnknownPlugin { .. }))
                if !self.unloaded_libraries().is_empty() =>
            {
                Ok(format!(
                    "{NOT_CHECKED}{line} ({e}; it may come from a plugin library of `[plugins] load`, which validation does not load)"
                ))
            }
            Err(e) => Err(e),
        }
    }
}
