//! `vadf._native`: the `vadf` Python package's compiled half (see
//! `python/README.md`). It binds `vadf-runtime` and the built-in plugins:
//! every object is built from a component table, given as a Python dict or
//! taken from a vadf TOML config, by the same registry as the `vadf` binary.
mod aln;
mod convert;
mod data;
mod error;
mod hvts;
mod noise;
mod policy;
mod robot;

use pyo3::prelude::*;

// The plugin crates are linked for their `inventory` registrations only.
use vadf_aln as _;
use vadf_arx5 as _;
use vadf_data as _;
use vadf_dp3 as _;
use vadf_dp_transformer as _;
use vadf_dp_unet as _;
use vadf_gym as _;
use vadf_noise as _;
use vadf_ollama as _;
use vadf_openai as _;
use vadf_sim as _;
use vadf_torchscript as _;
use vadf_vision as _;

/// The address of a tensor's data as the native side sees it: equal to
/// `tensor.data_ptr()` in Python, because tensors cross without a copy.
#[pyfunction]
fn data_ptr(tensor: convert::TensorArg) -> usize {
    tensor.data_ptr() as usize
}

/// The names of the registered plugins of each kind (`vadf plugins`).
#[pyfunction]
fn plugins() -> PyResult<Vec<(String, String, String)>> {
    let reg = vadf_api::Registry::with_builtins().map_err(error::api_error)?;
    Ok(reg
        .list()
        .into_iter()
        .map(|r| {
            (
                r.entry.kind().to_string(),
                r.entry.name.to_string(),
                r.entry.description.to_string(),
            )
        })
        .collect())
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    error::register(m)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("TORCH_VERSION", "2.13.0")?;
    m.add_class::<aln::TimestepSampler>()?;
    m.add_class::<aln::EpisodeSampler>()?;
    m.add_class::<noise::NoiseScheduler>()?;
    m.add_class::<hvts::Scheduler>()?;
    m.add_class::<data::Dataset>()?;
    m.add_class::<policy::Policy>()?;
    m.add_class::<robot::Robot>()?;
    m.add_function(wrap_pyfunction!(hvts::plan_table, m)?)?;
    m.add_function(wrap_pyfunction!(data_ptr, m)?)?;
    m.add_function(wrap_pyfunction!(plugins, m)?)?;
    Ok(())
}
