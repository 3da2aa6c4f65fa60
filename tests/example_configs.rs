//! Every run config in `examples/configs/` is checked as `vadf validate`
//! checks it, its plugin libraries loaded as `vadf train --allow-plugin LIB`
//! loads them (`Composition::load`, `load_plugins`, `validate`: plugin libraries, kinds,
//! every component's parameters and ranges, `[train]`, `[eval]` and each
//! variant), so a config that rots (a renamed or misspelt key, a plugin or
//! option gone, a value out of range) fails CI.
//!
//! What a user downloads or builds is not in CI: the Push-T zarr, the DP3
//! zarr and the example plugin's cdylib. For those configs the test copies
//! the config into a scratch tree laid out like the repository and puts a
//! stand-in at the path the config names (a Diffusion Policy replay-buffer
//! fixture, a written zarr, the freshly built cdylib), so their relative
//! paths and keys are checked too; the zarr stand-ins are also loaded
//! through the config's `[dataset]` table and checked against `[policy]`.
mod common;

use std::path::{Path, PathBuf};

use vadf::Composition;
use vadf_api::{EpisodeBuffer, Origin, PluginKind};

const CONFIGS: &str = "examples/configs";

/// What a config needs that the repository does not hold, and what stands in for it.
#[derive(Debug, Clone, Copy)]
enum External {
    /// `[plugins] load`: the example plugin's cdylib (built by the test, as
    /// `tests/dynamic_plugin.rs` does).
    ExamplePlugin,
    /// `[dataset] path`: Diffusion Policy's `pusht_cchi_v7_replay.zarr`;
    /// stand-in: the DP-layout fixture (`data/{action, state, keypoint, img}`,
    /// written with zarr 2.18 by `tools/make_data_fixtures.py`).
    PushtZarr,
    /// `[dataset] path`: a DP3 MetaWorld zarr; stand-in: a replay buffer
    /// with DP3's `state` (agent_pos, 9) and `action` (4) widths.
    Dp3Zarr,
}

/// Configs with external files. Every other config must validate as it lies.
const EXTERNAL: &[(&str, External)] = &[
    ("pusht-gym-dpc.toml", External::PushtZarr),
    ("dp3-metaworld-zarr.toml", External::Dp3Zarr),
    ("dynamic-plugin.toml", External::ExamplePlugin),
];

/// Tables whose keys are the user's names, not options (any key is valid).
const FREE_FORM: &[&str] = &[
    "keypoints", // trajectory oracle: keypoint name -> state indices
    "kwargs",    // gym: gymnasium.make keyword arguments
];

/// The run configs: every `*.toml` in examples/configs except the schedule
/// tables `vadf hvts plan` writes next to them (`schedule*.toml`, git-ignored).
/// Configs whose plugins are behind a cargo feature of the root package, and
/// the plugin an unfeatured build does not know.
const FEATURE_GATED: &[(&str, &str)] = &[("hvts-qwen-local.toml", "qwen-local")];

/// Whether this build has the plugin a feature-gated config needs.
fn has_feature_plugin(config: &Path) -> bool {
    FEATURE_GATED
        .iter()
        .find(|(n, _)| name(config) == *n)
        .is_none_or(|_| cfg!(feature = "qwen-local"))
}

fn configs() -> Vec<PathBuf> {
    let dir = common::root().join(CONFIGS);
    let mut out: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            let name = p.file_name().unwrap().to_string_lossy();
            p.extension().is_some_and(|e| e == "toml") && !name.starts_with("schedule")
        })
        .collect();
    out.sort();
    assert!(!out.is_empty(), "no configs in {}", dir.display());
    out
}

fn name(p: &Path) -> String {
    p.file_name().unwrap().to_string_lossy().into_owned()
}

fn external(p: &Path) -> Option<External> {
    EXTERNAL
        .iter()
        .find(|(n, _)| *n == name(p))
        .map(|(_, e)| *e)
}

fn doc(text: &str) -> toml::Table {
    toml::from_str(text).unwrap()
}

/// `[dataset] path` of a config, resolved against `config`'s folder.
fn dataset_path(config: &Path, d: &toml::Table) -> PathBuf {
    let p = d["dataset"]["path"]
        .as_str()
        .expect("[dataset] path is a string");
    config.parent().unwrap().join(p)
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}

/// Puts the stand-in for `ext` where the config at `config` (inside a
/// scratch tree laid out like the repository) expects it.
fn provide(ext: External, config: &Path) {
    let d = doc(&std::fs::read_to_string(config).unwrap());
    match ext {
        External::ExamplePlugin => {
            let libs = d["plugins"]["load"].as_array().expect("[plugins] load");
            assert!(
                !libs.is_empty(),
                "{}: [plugins] load is empty",
                config.display()
            );
            let built = common::example_plugin();
            for lib in libs {
                let rel = lib.as_str().expect("[plugins] load holds paths");
                let dst = config.parent().unwrap().join(rel);
                assert_eq!(
                    dst.file_name(),
                    built.file_name(),
                    "{}: only the example plugin can be stood in for",
                    config.display()
                );
                std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
                std::fs::copy(&built, &dst).unwrap();
            }
        }
        External::PushtZarr => copy_dir(
            &common::root().join("tests/fixtures/data/replay.zarr"),
            &dataset_path(config, &d),
        ),
        External::Dp3Zarr => {
            let (s, a) = (9usize, 4usize);
            let mut b = EpisodeBuffer {
                state_dim: s,
                action_dim: a,
                ..Default::default()
            };
            for (e, len) in [5usize, 7].into_iter().enumerate() {
                let row = |t: usize, n: usize| -> Vec<f32> {
                    (0..n).map(|i| (e * 100 + t * n + i) as f32).collect()
                };
                b.push_episode(
                    &(0..len).map(|t| row(t, s)).collect::<Vec<_>>(),
                    &(0..len).map(|t| row(t, a)).collect::<Vec<_>>(),
                )
                .unwrap();
            }
            let path = dataset_path(config, &d);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            vadf_data::write_replay_zarr(&b, &path, &vadf_data::ReplayKeys::default()).unwrap();
        }
    }
}

/// The config at the path `vadf validate` would be given: in the repository,
/// or (when it needs external files) a copy in `scratch/examples/configs/`
/// with its stand-ins in place.
fn placed(config: &Path, scratch: &Path) -> PathBuf {
    match external(config) {
        None => config.to_path_buf(),
        Some(_) => mirrored(config, scratch),
    }
}

/// A copy of the config in `scratch/examples/configs/` (stand-ins in place
/// when it needs them), for tests that write variants of it next to it.
fn mirrored(config: &Path, scratch: &Path) -> PathBuf {
    let dst = scratch.join(CONFIGS).join(name(config));
    std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
    std::fs::copy(config, &dst).unwrap();
    if let Some(ext) = external(config) {
        provide(ext, &dst);
    }
    dst
}

/// What `vadf validate CONFIG` does, with the config's plugin libraries
/// (the stand-ins the test placed) allowed and loaded first.
fn validate(path: &Path) -> vadf_api::Result<Composition> {
    let mut comp = Composition::load(path)?;
    comp.load_plugins(&allow_placed(&comp)?)?;
    comp.validate()?;
    Ok(comp)
}

/// Every library the config names that exists (the test placed it).
fn allow_placed(comp: &Composition) -> vadf_api::Result<vadf_runtime::AllowList> {
    let mut allow = vadf_runtime::AllowList::none();
    for lib in comp.libraries.iter().filter(|l| l.exists()) {
        allow.allow(lib)?;
    }
    Ok(allow)
}

#[test]
fn every_example_config_validates() {
    let all = configs();
    for (n, _) in EXTERNAL {
        assert!(
            all.iter().any(|p| name(p) == *n),
            "EXTERNAL names {n}, which is not in {CONFIGS}: update the list"
        );
    }
    let scratch = tempfile::tempdir().unwrap();
    let mut failures = Vec::new();
    for config in &all {
        let path = placed(config, scratch.path());
        if !has_feature_plugin(config) {
            // Without the feature the config is refused, naming the plugin.
            let plugin = FEATURE_GATED
                .iter()
                .find(|(n, _)| name(config) == *n)
                .unwrap()
                .1;
            let Err(e) = validate(&path) else {
                panic!(
                    "{} validated in a build without the `{plugin}` feature",
                    name(config)
                );
            };
            let e = vadf::error_chain(&e);
            assert!(
                e.contains(&format!("unknown vlm plugin `{plugin}`")),
                "{}: {e}",
                name(config)
            );
            continue;
        }
        let comp = match validate(&path) {
            Ok(c) => c,
            Err(e) => {
                failures.push(format!("{}: {}", name(config), vadf::error_chain(&e)));
                continue;
            }
        };
        // What `vadf train` checks next: the dataset loads with the config's
        // keys and its widths are the policy's.
        if matches!(
            external(config),
            Some(External::PushtZarr | External::Dp3Zarr)
        ) {
            let ds = comp
                .registry
                .build_dataset(
                    &comp.context("dataset").unwrap(),
                    comp.require("dataset", "test").unwrap(),
                )
                .unwrap();
            let b = ds
                .load()
                .unwrap_or_else(|e| panic!("{}: {}", name(config), vadf::error_chain(&e)));
            b.validate().unwrap();
            let p = &comp.config.policy;
            assert_eq!(
                (b.state_dim, b.action_dim),
                (p.state_dim, p.action_dim),
                "{}: dataset widths vs [policy]",
                name(config)
            );
            assert!(b.n_episodes() > 1, "{}", name(config));
        }
        if matches!(external(config), Some(External::ExamplePlugin)) {
            let r = comp
                .registry
                .get(PluginKind::Denoiser, "mlp-denoiser")
                .expect("the library registered its denoiser");
            assert!(
                matches!(&r.origin, Origin::Library(l) if l.starts_with(scratch.path().canonicalize().unwrap())),
                "{:?}",
                r.origin
            );
        }
    }
    assert!(
        failures.is_empty(),
        "example configs that do not validate:\n{}",
        failures.join("\n")
    );
}

#[test]
fn the_pusht_config_names_the_observation_both_sides_share() {
    // DP's zarr `state` (agent xy, block xy, block angle) and gym-pusht's
    // obs_type "state" are the same 5 values; the 20-dim keypoint obs has no
    // gym-pusht counterpart (it gives 18). Guard the pairing the comments explain.
    let d = doc(
        &std::fs::read_to_string(common::root().join(CONFIGS).join("pusht-gym-dpc.toml")).unwrap(),
    );
    assert_eq!(d["policy"]["state_dim"].as_integer(), Some(5));
    assert_eq!(
        d["dataset"]["obs_keys"].as_array().unwrap(),
        &vec![toml::Value::from("state")]
    );
    assert_eq!(d["robot"]["kind"].as_str(), Some("gym"));
    assert_eq!(d["robot"]["kwargs"]["obs_type"].as_str(), Some("state"));
    // The stand-in really has DP's layout: the keypoint obs would be 20 wide.
    let state = std::fs::read_to_string(
        common::root().join("tests/fixtures/data/replay.zarr/data/state/.zarray"),
    )
    .unwrap();
    assert!(
        state.replace([' ', '\n'], "").contains("\"shape\":[16,5]"),
        "{state}"
    );
}

#[test]
fn a_missing_external_file_is_an_error_naming_it() {
    // Without its stand-in, the plugin config is refused naming the library
    // (what a user sees before building the cdylib); the zarr configs
    // validate (no data is read by `validate`) and fail at load naming the path.
    let scratch = tempfile::tempdir().unwrap();
    let dir = scratch.path().join(CONFIGS);
    std::fs::create_dir_all(&dir).unwrap();
    for (n, ext) in EXTERNAL {
        let dst = dir.join(n);
        std::fs::copy(common::root().join(CONFIGS).join(n), &dst).unwrap();
        match ext {
            External::ExamplePlugin => {
                let mut comp = Composition::load(&dst).unwrap();
                let e = comp
                    .load_plugins(&vadf_runtime::AllowList::none())
                    .err()
                    .expect("refused without the library");
                let msg = vadf::error_chain(&e);
                assert!(msg.contains("libvadf_plugin_mlp_denoiser"), "{msg}");
            }
            External::PushtZarr | External::Dp3Zarr => {
                let comp = validate(&dst).unwrap();
                let want = dataset_path(&dst, &doc(&std::fs::read_to_string(&dst).unwrap()));
                let ds = comp
                    .registry
                    .build_dataset(
                        &comp.context("dataset").unwrap(),
                        comp.require("dataset", "test").unwrap(),
                    )
                    .unwrap();
                let msg = vadf::error_chain(&ds.load().err().expect("no data there"));
                let shown = want.file_name().unwrap().to_string_lossy().into_owned();
                assert!(msg.contains(&shown), "{n}: {msg}");
            }
        }
    }
}

/// Every table of a document (array-of-tables elements included), as paths.
fn table_paths(t: &toml::Table, prefix: &mut Vec<Seg>, out: &mut Vec<Vec<Seg>>) {
    out.push(prefix.clone());
    for (k, v) in t {
        if FREE_FORM.contains(&k.as_str()) {
            continue;
        }
        match v {
            toml::Value::Table(sub) => {
                prefix.push(Seg::Key(k.clone()));
                table_paths(sub, prefix, out);
                prefix.pop();
            }
            toml::Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    if let toml::Value::Table(sub) = x {
                        prefix.push(Seg::Key(k.clone()));
                        prefix.push(Seg::Index(i));
                        table_paths(sub, prefix, out);
                        prefix.pop();
                        prefix.pop();
                    }
                }
            }
            _ => {}
        }
    }
}

#[derive(Debug, Clone)]
enum Seg {
    Key(String),
    Index(usize),
}

fn at<'a>(mut t: &'a mut toml::Table, path: &[Seg]) -> &'a mut toml::Table {
    let mut i = 0;
    while i < path.len() {
        let Seg::Key(k) = &path[i] else {
            unreachable!()
        };
        let v = t.get_mut(k).unwrap();
        t = match path.get(i + 1) {
            Some(Seg::Index(j)) => {
                i += 1;
                v.as_array_mut().unwrap()[*j].as_table_mut().unwrap()
            }
            _ => v.as_table_mut().unwrap(),
        };
        i += 1;
    }
    t
}

fn show(path: &[Seg]) -> String {
    let s: Vec<String> = path
        .iter()
        .map(|s| match s {
            Seg::Key(k) => k.clone(),
            Seg::Index(i) => i.to_string(),
        })
        .collect();
    if s.is_empty() {
        "<top level>".into()
    } else {
        s.join(".")
    }
}

#[test]
fn a_misspelt_key_in_any_table_of_any_example_is_refused() {
    // The check above can fail: a key no plugin knows, added to any table of
    // any example (top level, [policy], every component, [train] and its
    // samplers and EMA, [eval] and each variant's tables, nested oracles and
    // providers, inline tables), makes validation fail naming the key.
    const TYPO: &str = "vadf_typo_key";
    let scratch = tempfile::tempdir().unwrap();
    let mut accepted = Vec::new();
    for config in configs().into_iter().filter(|c| has_feature_plugin(c)) {
        // In the scratch tree: the mutants are written next to the config.
        let path = mirrored(&config, scratch.path());
        let d = doc(&std::fs::read_to_string(&path).unwrap());
        let mut paths = Vec::new();
        table_paths(&d, &mut Vec::new(), &mut paths);
        assert!(paths.len() > 1, "{}", name(&config));
        // Each mutant next to the config, so relative paths still resolve.
        let mutant = path.with_file_name(format!("mutant-{}", name(&config)));
        for p in &paths {
            let mut m = d.clone();
            at(&mut m, p).insert(TYPO.into(), toml::Value::Integer(1));
            std::fs::write(&mutant, toml::to_string(&m).unwrap()).unwrap();
            match validate(&mutant) {
                Ok(_) => accepted.push(format!("{}: {}", name(&config), show(p))),
                Err(e) => {
                    let msg = vadf::error_chain(&e);
                    assert!(msg.contains(TYPO), "{}: {}: {msg}", name(&config), show(p));
                }
            }
        }
        std::fs::remove_file(&mutant).unwrap();
    }
    assert!(
        accepted.is_empty(),
        "tables that accept an unknown key:\n{}",
        accepted.join("\n")
    );
}

/// The count a config's header states for `vadf inspect params <it>`
/// (`... -> 288,378,562 parameters`), if it states one.
fn stated_parameters(text: &str, file: &str) -> Option<i64> {
    let line = text
        .lines()
        .find(|l| l.contains(&format!("vadf inspect params {CONFIGS}/{file}")))?;
    let after = line.split("->").nth(1)?;
    let digits: String = after
        .split_whitespace()
        .next()?
        .chars()
        .filter(|c| *c != ',')
        .collect();
    digits.parse().ok()
}

/// The parameter counts the configs state (DP's image Push-T DP-C, LeRobot's
/// diffusion_pusht, DP's low-dim DP-T: the references' own counts, from
/// tools/make_vision_fixtures.py and tools/make_dpt_fixture.py) are what
/// `vadf inspect params` counts in the built backbone.
#[test]
fn stated_parameter_counts_are_the_built_backbones() {
    let mut checked = Vec::new();
    for path in configs().into_iter().filter(|p| external(p).is_none()) {
        let text = std::fs::read_to_string(&path).unwrap();
        let Some(stated) = stated_parameters(&text, &name(&path)) else {
            continue;
        };
        let comp = Composition::from_str(&path, &text).unwrap();
        let count = vadf::cli::inspect::param_count(&comp).unwrap();
        assert_eq!(count.total, stated, "{}", name(&path));
        checked.push(name(&path));
    }
    for must in [
        "dp-image-pusht.toml",
        "lerobot-diffusion-pusht.toml",
        "pusht-dpt-params.toml",
    ] {
        assert!(
            checked.iter().any(|c| c == must),
            "{must} states no count: {checked:?}"
        );
    }
}
