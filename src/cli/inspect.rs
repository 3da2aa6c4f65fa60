//! `vadf inspect`: look inside a configured model.
use std::collections::BTreeMap;

use std::path::{Path, PathBuf};

use tch::{Kind, Tensor};
use vadf_api::{Denoiser, ObsBatch, PolicyDims, Result, VadfError};
use vadf_runtime::checkpoint::Weights;
use vadf_runtime::Composition;

/// `vadf inspect` subcommands.
#[derive(clap::Subcommand)]
pub enum Command {
    /// Parameter count of the config's backbone, total and per module.
    Params {
        /// The TOML config.
        config: PathBuf,
        /// `--allow-plugin PATH` (plugin libraries it may load), `--set KEY=VALUE` (overrides).
        #[command(flatten)]
        plugins: super::ConfigArgs,
    },
    /// Run a checkpoint's network on inputs from a safetensors file
    /// (`sample`, `timestep`, and `obs` or `cond`); writes `output`.
    Forward {
        /// Checkpoint directory.
        checkpoint: PathBuf,
        /// safetensors file of inputs.
        #[arg(long)]
        inputs: PathBuf,
        /// safetensors file to write.
        #[arg(long)]
        out: PathBuf,
        /// Use the raw model weights instead of the EMA weights.
        #[arg(long)]
        model_weights: bool,
        /// `--allow-plugin PATH` (plugin libraries it may load), `--set KEY=VALUE` (overrides).
        #[command(flatten)]
        plugins: super::ConfigArgs,
    },
}

/// Runs the subcommand.
pub fn run(c: Command) -> Result<()> {
    match c {
        Command::Params { config, plugins } => {
            let comp = plugins.compose(&config)?;
            let count = param_count(&comp)?;
            for (module, n) in &count.by_module {
                println!("{module:<32} {:>14}", thousands(*n));
            }
            println!("{} parameters: {}", count.backbone, thousands(count.total));
        }
        Command::Forward {
            checkpoint,
            inputs,
            out,
            model_weights,
            plugins,
        } => {
            let w = if model_weights {
                Weights::Model
            } else {
                Weights::Ema
            };
            forward(&checkpoint, &inputs, &out, w, &plugins.list()?)?;
            println!("wrote {}", out.display());
        }
    }
    Ok(())
}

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

/// Builds the config's backbone (`what` names who needs it, for the error
/// of a config without one).
pub(crate) fn build_backbone(comp: &Composition, what: &str) -> Result<Box<dyn Denoiser>> {
    let table = comp.require("backbone", what)?;
    let ctx = comp.context("backbone")?;
    comp.registry.build_denoiser(&ctx, table)
}

/// A denoiser's variables, sorted by name.
pub(crate) fn sorted_variables(denoiser: &dyn Denoiser) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = denoiser.var_store().variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Runs a checkpoint's network on given inputs: the tool to verify a weight
/// conversion against the Python original.
///
/// `inputs` is a safetensors file with `sample` `[B, horizon, action_dim]`,
/// `timestep` `[B]` (int64) and either `obs` `[B, n_obs_steps, state_dim]`
/// (already normalised, as the network sees it; with `image`
/// `[B, n_obs_steps, 3, H, W]` in `[0, 1]` and `points` `[B, n_obs_steps, N, 3]`
/// for backbones that see them) or `cond` (the backbone's condition).
/// Writes `output` (and `cond`) to `out`.
pub fn forward(
    checkpoint: &Path,
    inputs: &Path,
    out: &Path,
    weights: Weights,
    allow: &vadf_runtime::AllowList,
) -> Result<()> {
    let (comp, denoiser) = checkpoint_backbone(checkpoint, weights, allow)?;
    let inputs = InputFile::read(inputs)?;
    let p = &comp.config.policy;
    let (sample, timestep) = sample_and_timestep(&inputs, p)?;
    let _g = tch::no_grad_guard();
    let cond = condition(denoiser.as_ref(), &inputs, p, sample.size()[0])?;
    let output = denoiser.predict(
        &sample.to_kind(Kind::Float),
        &timestep.to_kind(Kind::Int64),
        &cond,
        false,
    )?;
    write_output(out, &output, &cond)
}

/// A checkpoint's config and its backbone with the checkpoint's `weights` loaded.
fn checkpoint_backbone(
    checkpoint: &Path,
    weights: Weights,
    allow: &vadf_runtime::AllowList,
) -> Result<(Composition, Box<dyn Denoiser>)> {
    let text = vadf_runtime::checkpoint::read_config(checkpoint)?;
    let mut comp = Composition::from_str(
        &checkpoint.join(vadf_runtime::checkpoint::files::CONFIG),
        &text,
    )?;
    comp.load_plugins(allow)?;
    let mut denoiser = build_backbone(&comp, "`vadf inspect forward`")?;
    vadf_runtime::checkpoint::load_weights(checkpoint, denoiser.var_store_mut(), weights)?;
    Ok((comp, denoiser))
}

/// The inputs file of `vadf inspect forward`: its tensors, by name.
struct InputFile<'a> {
    path: &'a Path,
    tensors: Vec<(String, Tensor)>,
}

impl<'a> InputFile<'a> {
    /// Reads the safetensors file at `path`.
    fn read(path: &'a Path) -> Result<Self> {
        let tensors = vadf_runtime::checkpoint::read_tensors(path)?;
        Ok(InputFile { path, tensors })
    }

    /// The tensor called `name`, if there is one.
    fn get(&self, name: &str) -> Option<Tensor> {
        self.tensors
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, t)| t.shallow_clone())
    }

    /// The tensor called `name`, which the file must have.
    fn require(&self, name: &str) -> Result<Tensor> {
        self.get(name)
            .ok_or_else(|| self.error(&format!("no tensor `{name}`")))
    }

    /// An error about the file: `message`, then the tensors it has.
    fn error(&self, message: &str) -> VadfError {
        let names = self
            .tensors
            .iter()
            .map(|(n, _)| n.as_str())
            .collect::<Vec<_>>()
            .join(", ");
        VadfError::invalid(
            self.path.display().to_string(),
            format!("{message} (has: {names})"),
        )
    }
}

/// The inputs' `sample` (`[B, horizon, action_dim]`, no NaN) and `timestep` (`[B]`).
fn sample_and_timestep(inputs: &InputFile, p: &PolicyDims) -> Result<(Tensor, Tensor)> {
    let sample = inputs.require("sample")?;
    let want = [p.horizon as i64, p.action_dim as i64];
    if sample.dim() != 3 || sample.size()[1..] != want {
        return Err(VadfError::shape(
            "sample",
            format!("[B, {}, {}]", want[0], want[1]),
            format!("{:?}", sample.size()),
        ));
    }
    let b = sample.size()[0];
    let timestep = inputs.require("timestep")?;
    if timestep.size() != [b] {
        return Err(VadfError::shape(
            "timestep",
            format!("[{b}]"),
            format!("{:?}", timestep.size()),
        ));
    }
    if sample.isnan().any().int64_value(&[]) != 0 {
        return Err(VadfError::invalid("sample", "contains NaN"));
    }
    Ok((sample, timestep))
}

/// The backbone's condition for a batch of `b`: the inputs' `cond`, else their
/// `obs` (`[B, n_obs_steps, state_dim]`) encoded.
fn condition(
    denoiser: &dyn Denoiser,
    inputs: &InputFile,
    p: &PolicyDims,
    b: i64,
) -> Result<Tensor> {
    match (inputs.get("cond"), inputs.get("obs")) {
        (Some(c), _) => Ok(c),
        (None, Some(obs)) => {
            let want = [b, p.n_obs_steps as i64, p.state_dim as i64];
            if obs.size() != want {
                return Err(VadfError::shape(
                    "obs",
                    format!("{want:?}"),
                    format!("{:?}", obs.size()),
                ));
            }
            denoiser.encode(
                &ObsBatch {
                    state: obs.to_kind(Kind::Float),
                    image: inputs.get("image").map(|t| t.to_kind(Kind::Float)),
                    points: inputs.get("points").map(|t| t.to_kind(Kind::Float)),
                },
                false,
            )
        }
        (None, None) => Err(inputs.error("needs `obs` or `cond`")),
    }
}

/// Writes `output` and `cond` to the safetensors file `out`.
fn write_output(out: &Path, output: &Tensor, cond: &Tensor) -> Result<()> {
    // predict's output may be a strided view (the U-Net's final transpose)
    let (output, cond) = (output.contiguous(), cond.contiguous());
    Tensor::write_safetensors(&[("output", &output), ("cond", &cond)], out)
        .map_err(|e| VadfError::invalid(out.display().to_string(), format!("cannot write: {e}")))?;
    Ok(())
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
