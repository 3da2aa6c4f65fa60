//! # vadf-noise
//!
//! DDPM and DDIM implementations of [`vadf_api::NoiseScheduler`], equivalent
//! to diffusers' `DDPMScheduler` and `DDIMScheduler` for the options
//! Diffusion Policy and DP3 use, with diffusers' three timestep spacings
//! ("leading", the default, "trailing" and "linspace"; see [`TimestepSpacing`]). Unlike diffusers
//! there is no `set_timesteps` state: `timesteps(n_d)` and `step(.., n_d, ..)`
//! take the step count on every call, because HVTS changes it every chunk.
//!
//! Registered as the noise-scheduler plugins `ddpm` and `ddim`.
#![warn(missing_docs)]

mod ddim;
mod ddpm;
mod error;
mod schedule;

pub use ddim::{Ddim, DdimConfig};
pub use ddpm::{Ddpm, DdpmConfig, VarianceType};
pub use error::NoiseError;
pub use schedule::{BetaSchedule, Schedule, TimestepSpacing};

use vadf_api::{BuildContext, NoiseScheduler, Result};

fn config_error(ctx: &BuildContext, e: NoiseError) -> vadf_api::VadfError {
    match e {
        NoiseError::Config { key, message } => ctx.config_error(key, message),
        other => other.into(),
    }
}

fn validate_ddpm(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<()> {
    let c: DdpmConfig = ctx.parse(table)?;
    c.validate().map_err(|e| config_error(ctx, e))
}

fn build_ddpm(
    ctx: &BuildContext,
    table: &vadf_api::toml::Table,
) -> Result<Box<dyn NoiseScheduler>> {
    let c: DdpmConfig = ctx.parse(table)?;
    Ok(Box::new(Ddpm::new(c).map_err(|e| config_error(ctx, e))?))
}

fn validate_ddim(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<()> {
    let c: DdimConfig = ctx.parse(table)?;
    c.validate().map_err(|e| config_error(ctx, e))
}

fn build_ddim(
    ctx: &BuildContext,
    table: &vadf_api::toml::Table,
) -> Result<Box<dyn NoiseScheduler>> {
    let c: DdimConfig = ctx.parse(table)?;
    Ok(Box::new(Ddim::new(c).map_err(|e| config_error(ctx, e))?))
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "ddpm",
        description: "DDPM ancestral sampling (diffusers DDPMScheduler, leading/trailing/linspace spacing); needs variance noise",
        validate: validate_ddpm,
        build: vadf_api::Constructor::NoiseScheduler(build_ddpm),
    }
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "ddim",
        description: "DDIM sampling (diffusers DDIMScheduler, leading/trailing/linspace spacing); deterministic at eta = 0",
        validate: validate_ddim,
        build: vadf_api::Constructor::NoiseScheduler(build_ddim),
    }
}
