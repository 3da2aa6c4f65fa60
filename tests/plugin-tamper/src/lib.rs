//! A plugin library with a header whose fields the build can override:
//! `TAMPER_MAGIC` (any value: wrong magic), `TAMPER_HEADER_VERSION`,
//! `TAMPER_API_VERSION`, `TAMPER_FINGERPRINT`, `TAMPER_RUSTC`,
//! `TAMPER_TORCH`, `TAMPER_TARGET`, `TAMPER_DEPENDENCIES` (the whole
//! `name=version;` list), `TAMPER_LAYOUT` (any value: another layout hash),
//! `TAMPER_PANIC` (register panics); the feature `duplicate` adds a last
//! plugin named like the built-in scheduler `fixed`. Untampered, it loads and
//! registers a scheduler that is never built, a robot whose `act` panics and
//! a VLM whose `chat` panics. Used by the host's tests only.
use std::path::PathBuf;

use vadf_api::abi::*;
use vadf_api::{
    async_trait, BuildContext, Constructor, Observation, PluginEntry, Registrar, Result, RobotIo,
    RobotSpec, Scheduler, StepOutcome, Vlm, VlmReply, VlmRequest,
};

const fn or(over: Option<&'static str>, default: &'static str) -> &'static str {
    match over {
        Some(s) => s,
        None => default,
    }
}

static HEADER: PluginHeader = PluginHeader {
    magic: if option_env!("TAMPER_MAGIC").is_some() {
        *b"NOTVADF!"
    } else {
        PLUGIN_MAGIC
    },
    header_version: if option_env!("TAMPER_HEADER_VERSION").is_some() {
        HEADER_VERSION + 1
    } else {
        HEADER_VERSION
    },
    plugin_name: FfiStr::new("tamper"),
    api_version: FfiStr::new(or(option_env!("TAMPER_API_VERSION"), API_VERSION)),
    api_fingerprint: FfiStr::new(or(option_env!("TAMPER_FINGERPRINT"), API_FINGERPRINT)),
    rustc_version: FfiStr::new(or(option_env!("TAMPER_RUSTC"), RUSTC_VERSION)),
    torch_version: FfiStr::new(or(option_env!("TAMPER_TORCH"), TORCH_VERSION)),
    target: FfiStr::new(or(option_env!("TAMPER_TARGET"), TARGET)),
    dependencies: FfiStr::new(or(option_env!("TAMPER_DEPENDENCIES"), DEPENDENCIES_TEXT)),
    layout: if option_env!("TAMPER_LAYOUT").is_some() {
        LAYOUT ^ 1
    } else {
        LAYOUT
    },
    register,
};

unsafe extern "C" fn register(registrar: *mut Registrar) -> FfiStr {
    // Like export_plugin!: panics are caught here, they cannot unwind into the host.
    register_guarded(&mut *registrar, add)
}

fn add(r: &mut Registrar) {
    if option_env!("TAMPER_PANIC").is_some() {
        panic!("register panicked on purpose");
    }
    r.add(PluginEntry {
        name: "tamper-scheduler-test",
        description: "fixture plugin of the tamper tests",
        validate: |_, _| Ok(()),
        build: Constructor::Scheduler(build_scheduler),
    });
    r.add(PluginEntry {
        name: "tamper-panicky-robot",
        description: "a robot whose act panics; safe_stop writes `stop_file`",
        validate: |ctx, t| stop_file(ctx, t).map(|_| ()),
        build: Constructor::RobotIo(|ctx, t| {
            Ok(Box::new(PanickyRobot {
                spec: RobotSpec {
                    name: "panicky".into(),
                    state_dim: 2,
                    action_dim: 2,
                    control_hz: 10.0,
                    action_low: vec![-1.0; 2],
                    action_high: vec![1.0; 2],
                    max_steps: 10,
                    frame_size: None,
                    physical: false,
                },
                stop_file: stop_file(ctx, t)?,
            }))
        }),
    });
    r.add(PluginEntry {
        name: "tamper-panicky-vlm",
        description: "a VLM whose chat panics",
        validate: |_, _| Ok(()),
        build: Constructor::Vlm(|_, _| Ok(Box::new(PanickyVlm))),
    });
    if cfg!(feature = "duplicate") {
        r.add(PluginEntry {
            name: "fixed",
            description: "takes the name of a built-in scheduler",
            validate: |_, _| Ok(()),
            build: Constructor::Scheduler(build_scheduler),
        });
    }
}

fn build_scheduler(ctx: &BuildContext, _: &vadf_api::toml::Table) -> Result<Box<dyn Scheduler>> {
    Err(ctx.config_error("", "fixture plugin: not buildable"))
}

fn stop_file(ctx: &BuildContext, t: &vadf_api::toml::Table) -> Result<PathBuf> {
    match t.get("stop_file").and_then(|v| v.as_str()) {
        Some(p) => Ok(PathBuf::from(p)),
        None => Err(ctx.config_error("stop_file", "missing; a path for safe_stop to write")),
    }
}

struct PanickyRobot {
    spec: RobotSpec,
    stop_file: PathBuf,
}

impl RobotIo for PanickyRobot {
    fn spec(&self) -> &RobotSpec {
        &self.spec
    }
    fn reset(&mut self, _: u64) -> Result<Observation> {
        Ok(Observation {
            state: vec![0.0; 2],
            ..Default::default()
        })
    }
    fn act(&mut self, _: &[f32]) -> Result<StepOutcome> {
        panic!("act panicked on purpose")
    }
    fn safe_stop(&mut self) -> Result<()> {
        std::fs::write(&self.stop_file, "stopped")
            .map_err(|e| vadf_api::VadfError::io(&self.stop_file, e))
    }
}

struct PanickyVlm;

#[async_trait]
impl Vlm for PanickyVlm {
    fn describe(&self) -> String {
        "tamper/panicky".into()
    }
    async fn chat(&self, _: &VlmRequest) -> Result<VlmReply> {
        panic!("chat panicked on purpose")
    }
}

/// Entry point.
#[cfg(not(feature = "no-entry"))]
#[no_mangle]
pub extern "C" fn vadf_plugin_entry_v1() -> *const PluginHeader {
    &HEADER
}

/// Keeps the header referenced when the entry symbol is left out.
#[cfg(feature = "no-entry")]
#[no_mangle]
pub extern "C" fn not_the_entry() -> *const PluginHeader {
    &HEADER
}
