//! Dynamic plugins end to end: the out-of-tree example cdylib loads through a
//! config and trains; tampered libraries are refused naming the field; a
//! library registers all its plugins or none; a panicking plugin object is
//! contained (a robot is safe-stopped); libraries stay mapped.
mod common;

use std::path::{Path, PathBuf};

use vadf::Composition;
use vadf_api::abi::{DEPENDENCIES_TEXT, LAYOUT};
use vadf_api::tch::{nn, nn::OptimizerConfig, Kind, Tensor};
use vadf_api::{ObsBatch, Origin, PluginKind, Registry, VadfError, VlmRequest};

fn write_config(dir: &Path, lib: &Path) -> PathBuf {
    let file = dir.join("run.toml");
    std::fs::write(
        &file,
        format!(
            r#"
name = "dyn"
seed = 3

[policy]
state_dim = 3
action_dim = 2
horizon = 8
n_obs_steps = 2
n_action_steps = 4

[backbone]
kind = "mlp-denoiser"
hidden = 128

[plugins]
load = ["{}"]
"#,
            lib.display()
        ),
    )
    .unwrap();
    file
}

#[test]
fn example_plugin_loads_from_config_and_trains() {
    let lib = common::example_plugin();
    let dir = tempfile::tempdir().unwrap();
    let file = write_config(dir.path(), &lib);
    let comp = Composition::load(&file).expect("config with the example plugin loads");
    let r = comp
        .registry
        .get(PluginKind::Denoiser, "mlp-denoiser")
        .expect("plugin registered");
    assert_eq!(r.origin, Origin::Library(lib.clone()));
    comp.validate().expect("config validates");

    let ctx = comp.context("backbone").unwrap();
    let denoiser = comp
        .registry
        .build_denoiser(&ctx, comp.table("backbone").unwrap())
        .unwrap();
    tch::manual_seed(0);
    let mut opt = nn::Adam::default()
        .build(denoiser.var_store(), 1e-3)
        .unwrap();

    // A real denoising objective: actions are a fixed function of the
    // observation window; learn to predict the injected noise.
    let (b, k) = (64i64, 100i64);
    let betas = Tensor::linspace(1e-4, 0.02, k, (Kind::Float, tch::Device::Cpu));
    let alpha_bar = (betas.neg() + 1.0).cumprod(0, Kind::Float);
    let mut losses = Vec::new();
    for _ in 0..150 {
        let state = Tensor::rand([b, 2, 3], (Kind::Float, tch::Device::Cpu)) * 2.0 - 1.0;
        let x0 = state
            .narrow(1, 1, 1)
            .narrow(2, 0, 2)
            .repeat([1, 8, 1])
            .tanh();
        let noise = Tensor::randn_like(&x0);
        let t = Tensor::randint(k, [b], (Kind::Int64, tch::Device::Cpu));
        let ab = alpha_bar.index_select(0, &t).view([b, 1, 1]);
        let noisy = &x0 * ab.sqrt() + &noise * (ab.neg() + 1.0).sqrt();
        let obs = ObsBatch {
            state,
            image: None,
            points: None,
        };
        let cond = denoiser.encode(&obs, true).unwrap();
        let pred = denoiser.predict(&noisy, &t, &cond, true).unwrap();
        let loss = (pred - noise).square().mean(Kind::Float);
        opt.backward_step(&loss);
        losses.push(loss.double_value(&[]));
    }
    let first: f64 = losses[..10].iter().sum::<f64>() / 10.0;
    let last: f64 = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    assert!(
        last < 0.7 * first,
        "loss did not go down: first {first:.4}, last {last:.4}"
    );
}

#[test]
fn plugin_shape_errors_cross_the_boundary() {
    let lib = common::example_plugin();
    let dir = tempfile::tempdir().unwrap();
    let comp = Composition::load(&write_config(dir.path(), &lib)).unwrap();
    let ctx = comp.context("backbone").unwrap();
    let d = comp
        .registry
        .build_denoiser(&ctx, comp.table("backbone").unwrap())
        .unwrap();
    let obs = ObsBatch {
        state: Tensor::zeros([4, 2, 5], (Kind::Float, tch::Device::Cpu)),
        image: None,
        points: None,
    };
    let e = d.encode(&obs, false).unwrap_err();
    assert!(matches!(e, VadfError::Shape { .. }), "{e}");
    assert!(e.to_string().contains("obs.state"), "{e}");
}

fn tamper(envs: &[(&str, &str)], features: &[&str]) -> PathBuf {
    // Tests run in parallel; every variant is built to the same path.
    static BUILD: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one_at_a_time = BUILD.lock().unwrap_or_else(|e| e.into_inner());
    let manifest = common::root().join("tests/plugin-tamper/Cargo.toml");
    let built = common::build_cdylib(&manifest, features, envs);
    // Each variant overwrites the same artifact: keep a copy, under a name of
    // its own per call. Loaded libraries stay mapped (RTLD_NODELETE), and
    // writing over a mapped file would pull the pages from under the process
    // (SIGBUS).
    static COPIES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let copy = COPIES.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    let dir = std::env::temp_dir().join(format!("vadf-tamper-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let name = envs
        .iter()
        .map(|(k, _)| *k)
        .chain(features.iter().copied())
        .collect::<Vec<_>>()
        .join("-");
    let dst = dir.join(format!(
        "lib{}-{copy}.so",
        if name.is_empty() { "good" } else { &name }
    ));
    std::fs::copy(&built, &dst).unwrap();
    dst
}

fn refusal(lib: &Path) -> (String, String, String) {
    let mut reg = Registry::empty();
    match vadf_runtime::dynamic::load_library(lib, &mut reg) {
        Err(VadfError::PluginRefused {
            library,
            field,
            expected,
            found,
        }) => {
            assert_eq!(library, lib);
            assert!(
                reg.list().is_empty(),
                "a refused library registered nothing"
            );
            (field, expected, found)
        }
        Err(other) => panic!("expected a refusal, got {other}"),
        Ok(_) => panic!("{} was not refused", lib.display()),
    }
}

#[test]
fn tampered_headers_are_refused_field_by_field() {
    // The untampered fixture loads: the refusals below are due to the field alone.
    let mut reg = Registry::empty();
    let good = tamper(&[], &[]);
    let loaded =
        vadf_runtime::dynamic::load_library(&good, &mut reg).expect("untampered fixture loads");
    assert_eq!(
        loaded.plugins,
        vec![
            (PluginKind::Scheduler, "tamper-scheduler-test"),
            (PluginKind::RobotIo, "tamper-panicky-robot"),
            (PluginKind::Vlm, "tamper-panicky-vlm"),
        ]
    );

    let other_json = DEPENDENCIES_TEXT.replace("serde_json=1.0.157", "serde_json=1.0.99");
    let layout = format!("{:016x}", LAYOUT ^ 1);
    let cases: &[(&str, &str, &str, &str)] = &[
        ("TAMPER_MAGIC", "1", "magic", "NOTVADF!"),
        ("TAMPER_HEADER_VERSION", "1", "header_version", "3"),
        ("TAMPER_API_VERSION", "7.0.0", "api_version", "7.0.0"),
        (
            "TAMPER_FINGERPRINT",
            "0123456789abcdef",
            "api_fingerprint",
            "0123456789abcdef",
        ),
        (
            "TAMPER_RUSTC",
            "rustc 1.10.0 (cafebabe 2016-07-04)",
            "rustc_version",
            "rustc 1.10.0",
        ),
        // A plugin whose serde_json is another version (with vadf-api's exact
        // pins no build of vadf-api can have one: the header is tampered).
        (
            "TAMPER_DEPENDENCIES",
            &other_json,
            "dependency `serde_json`",
            "serde_json 1.0.99",
        ),
        ("TAMPER_LAYOUT", "1", "layout", &layout),
        ("TAMPER_TORCH", "2.5.1", "torch_version", "2.5.1"),
        (
            "TAMPER_TARGET",
            "aarch64-apple-darwin",
            "target",
            "aarch64-apple-darwin",
        ),
    ];
    for (var, value, field, found_part) in cases {
        let lib = tamper(&[(var, value)], &[]);
        let (f, expected, found) = refusal(&lib);
        assert_eq!(&f, field, "{var}");
        assert!(found.contains(found_part), "{var}: found `{found}`");
        assert!(
            !expected.is_empty() && expected != found,
            "{var}: expected `{expected}`"
        );
        let msg = VadfError::PluginRefused {
            library: lib.clone(),
            field: f,
            expected,
            found,
        }
        .to_string();
        assert!(
            msg.contains(lib.to_str().unwrap()) && msg.contains(field),
            "{msg}"
        );
    }
}

#[test]
fn missing_file_non_library_and_missing_symbol_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (f, _, _) = refusal(&dir.path().join("libnothere.so"));
    assert_eq!(f, "file");

    let text = dir.path().join("libtext.so");
    std::fs::write(&text, "not an ELF file").unwrap();
    let (f, _, found) = refusal(&text);
    assert_eq!(f, "library");
    assert!(!found.is_empty());

    let lib = tamper(&[], &["no-entry"]);
    let (f, expected, _) = refusal(&lib);
    assert_eq!(f, "entry symbol");
    assert!(expected.contains("vadf_plugin_entry_v1"));
}

#[test]
fn panicking_register_is_caught_and_the_process_goes_on() {
    let lib = tamper(&[("TAMPER_PANIC", "1")], &[]);
    let mut reg = Registry::empty();
    let e = vadf_runtime::dynamic::load_library(&lib, &mut reg).unwrap_err();
    assert!(matches!(e, VadfError::Panicked { .. }), "{e}");
    assert!(
        e.to_string().contains("register panicked on purpose"),
        "{e}"
    );
    // Still alive, and the registry is usable.
    assert!(reg.list().is_empty());
}

#[test]
fn a_refused_library_in_a_config_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let file = write_config(dir.path(), &dir.path().join("libmissing.so"));
    let e = Composition::load(&file).err().expect("refused");
    let msg = e.to_string();
    assert!(
        msg.contains("libmissing.so") && msg.contains("file"),
        "{msg}"
    );
}

#[test]
fn a_library_duplicating_a_builtin_registers_nothing() {
    let lib = tamper(&[], &["duplicate"]);
    let mut reg = Registry::with_builtins().unwrap();
    assert!(reg.get(PluginKind::Scheduler, "fixed").is_some());
    let before = reg.list().len();
    let e = vadf_runtime::dynamic::load_library(&lib, &mut reg).unwrap_err();
    let VadfError::DuplicatePlugin {
        kind,
        name,
        first,
        second,
    } = &e
    else {
        panic!("expected a duplicate, got {e}")
    };
    assert_eq!(
        (kind.as_str(), name.as_str(), first.as_str()),
        ("scheduler", "fixed", "built-in")
    );
    assert_eq!(second, lib.to_str().unwrap());
    let msg = e.to_string();
    assert!(
        msg.contains("`fixed`") && msg.contains("built-in") && msg.contains(lib.to_str().unwrap()),
        "{msg}"
    );
    // Its first three plugins were not registered either.
    assert_eq!(reg.list().len(), before);
    assert!(reg
        .get(PluginKind::Scheduler, "tamper-scheduler-test")
        .is_none());
    assert!(reg
        .get(PluginKind::RobotIo, "tamper-panicky-robot")
        .is_none());
}

#[test]
fn a_panicking_robot_in_a_library_is_contained_and_safe_stopped() {
    let lib = tamper(&[], &[]);
    let dir = tempfile::tempdir().unwrap();
    let comp = Composition::load(&write_config(dir.path(), &lib)).unwrap();
    let stop_file = dir.path().join("stopped");
    let table: vadf_api::toml::Table = vadf_api::toml::from_str(&format!(
        "kind = \"tamper-panicky-robot\"\nstop_file = {:?}",
        stop_file.to_str().unwrap()
    ))
    .unwrap();
    let ctx = comp.context("robot").unwrap();
    comp.registry
        .validate(&ctx, PluginKind::RobotIo, &table)
        .expect("the table crosses as TOML text and validates");
    let mut robot = comp.registry.build_robot(&ctx, &table).unwrap();
    robot.reset(0).unwrap();
    assert!(!stop_file.exists());
    let e = robot.act(&[0.0, 0.0]).unwrap_err();
    assert!(matches!(e, VadfError::Panicked { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("robot `tamper-panicky-robot`")
            && msg.contains(lib.to_str().unwrap())
            && msg.contains("in `act` panicked: act panicked on purpose")
            && msg.contains("safe-stopped"),
        "{msg}"
    );
    assert_eq!(std::fs::read_to_string(&stop_file).unwrap(), "stopped");
    // The process and the robot object go on.
    robot.reset(1).unwrap();
}

#[test]
fn a_panicking_vlm_future_in_a_library_is_an_error() {
    let lib = tamper(&[], &[]);
    let dir = tempfile::tempdir().unwrap();
    let comp = Composition::load(&write_config(dir.path(), &lib)).unwrap();
    let table: vadf_api::toml::Table =
        vadf_api::toml::from_str("kind = \"tamper-panicky-vlm\"").unwrap();
    let vlm = comp
        .registry
        .build_vlm(&comp.context("vlm").unwrap(), &table)
        .unwrap();
    let request = VlmRequest {
        system: None,
        parts: Vec::new(),
        decoding: Default::default(),
    };
    let mut fut = vlm.chat(&request);
    let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
    let std::task::Poll::Ready(r) = fut.as_mut().poll(&mut cx) else {
        panic!("a panicking chat finishes on its first poll")
    };
    let msg = r.unwrap_err().to_string();
    assert!(
        msg.contains("vlm `tamper-panicky-vlm`")
            && msg.contains("in `chat` panicked: chat panicked on purpose"),
        "{msg}"
    );
    assert_eq!(vlm.describe(), "tamper/panicky");
}

#[test]
fn a_loaded_library_stays_mapped() {
    use libloading::os::unix::{Library, RTLD_NOW};
    // A copy of its own: other tests load the fixture in this process.
    let dir = tempfile::tempdir().unwrap();
    let lib = dir.path().join("libmapped.so");
    std::fs::copy(tamper(&[], &[]), &lib).unwrap();
    // SAFETY: RTLD_NOLOAD only looks the library up; nothing runs.
    let resident =
        |p: &Path| unsafe { Library::open(Some(p), RTLD_NOW | libc::RTLD_NOLOAD) }.is_ok();
    assert!(!resident(&lib), "not loaded yet");
    let mut reg = Registry::empty();
    vadf_runtime::dynamic::load_library(&lib, &mut reg).unwrap();
    drop(reg);
    assert!(resident(&lib), "unmapped after its registry went");
}
