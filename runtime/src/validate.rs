//! `vadf validate`: every component table of a config checked (kinds
//! resolve, parameters parse, ranges hold) without building anything heavy.
use vadf_api::PluginKind;

use crate::config::{check_action_steps, Composition, COMPONENTS};
use crate::error::{Result, RuntimeError};

impl Composition {
    /// Checks every component table present (kinds resolve, parameters parse,
    /// ranges hold) without building anything heavy.
    pub fn validate(&self) -> Result<Vec<String>> {
        let mut checked = Vec::new();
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
                self.registry.validate(&ctx, kind, table)?;
                checked.push(format!("{key}: {} `{}`", kind, ctx.kind_of(table)?));
            }
        }
        if self.config.train.is_some() {
            crate::train::train_options(self)?;
            checked.push("train: options".into());
        }
        if self.config.eval.is_some() {
            crate::eval::eval_options(self)?;
            checked.push("eval: options and variants".into());
        }
        self.device()?;
        Ok(checked)
    }
}
