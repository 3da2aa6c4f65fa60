//! Nothing lost: `vadf train` SIGKILLed at random instants of many short
//! saves and at each crash point of the save protocol (the debug-build hook
//! `VADF_TEST_CRASH_AT`, `vadf_api::atomic`), then `vadf train --resume`,
//! ends bit-identical to an uninterrupted run (every checkpoint's manifest,
//! i.e. the SHA-256 of every file, and every metrics line's loss); and the
//! refusals around it: a non-empty run directory, a run name that leaves
//! `runs/`, a corrupt checkpoint file.
#[macro_use]
mod common;

use std::os::unix::process::ExitStatusExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::Duration;

use rand::Rng as _;
use vadf_runtime::checkpoint::manifest::{self, Manifest};
use vadf_runtime::trainer::MetricsLine;

const STEPS: usize = 8;

/// A tiny DP-C on four pick-place demos, ALN samplers (state to restore), a
/// checkpoint every step.
const CONFIG: &str = concat!(
    r#"
name = "crash-tiny"
seed = 3
device = "cpu"
"#,
    tiny_dpc_tables!(),
    r#"
[train]
steps = 8
batch_size = 8
lr = 1e-3
warmup_steps = 2
val_ratio = 0.25
val_every = 4
val_max_windows = 16
log_every = 1
checkpoint_every = 1
progress = false
"#,
    tiny_aln_samplers!(),
);

/// Milliseconds every crash point of a save sleeps (`VADF_TEST_CRASH_PAUSE_MS`),
/// so that random kills land inside saves.
const PAUSE_MS: u64 = 10;

fn vadf() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_vadf"));
    c.env("OMP_NUM_THREADS", "1")
        .env_remove("VADF_TEST_CRASH_AT")
        .env("VADF_TEST_CRASH_PAUSE_MS", PAUSE_MS.to_string())
        .env("VADF_LOG", "error");
    c
}

/// `vadf train CONFIG --run-dir DIR ARGS...`.
fn train(cfg: &Path, dir: &Path, args: &[&str]) -> Command {
    let mut c = vadf();
    c.arg("train").arg(cfg).arg("--run-dir").arg(dir).args(args);
    c
}

fn ok(out: Output) -> Output {
    assert!(
        out.status.success(),
        "vadf failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn stderr_of(out: &Output) -> String {
    assert!(!out.status.success(), "vadf should have refused");
    let e = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(e.starts_with("error: ") && !e.contains("panicked"), "{e}");
    e
}

fn ck(run: &Path, name: &str) -> PathBuf {
    run.join("checkpoints").join(name)
}

fn step(s: usize) -> String {
    format!("step_{s:08}")
}

/// Every checkpoint an uninterrupted run leaves.
fn all_checkpoints() -> Vec<String> {
    (1..STEPS).map(step).chain(["last".into()]).collect()
}

/// The uninterrupted run every other run must end equal to.
struct Reference {
    cfg: PathBuf,
    run: PathBuf,
}

/// Made once per test process in a pid-named folder of the target's tmp
/// (a static is never dropped), so the next process removes it with
/// `vadf_api::atomic::recover` as it would a dead writer's temp.
fn reference() -> &'static Reference {
    static R: OnceLock<Reference> = OnceLock::new();
    R.get_or_init(|| {
        let base = Path::new(env!("CARGO_TARGET_TMPDIR")).join("crash-safety-reference");
        vadf_api::atomic::recover(&base).unwrap();
        let dir = vadf_api::atomic::temp_sibling(&base).unwrap();
        std::fs::create_dir_all(&dir).unwrap();
        let cfg = dir.join("tiny.toml");
        std::fs::write(&cfg, CONFIG).unwrap();
        let run = dir.join("reference");
        ok(train(&cfg, &run, &[]).output().unwrap());
        Reference { cfg, run }
    })
}

/// The temps and moved-aside copies of saves in `run`'s checkpoints.
fn in_flight(run: &Path) -> Vec<String> {
    let Ok(entries) = std::fs::read_dir(run.join("checkpoints")) else {
        return Vec::new();
    };
    entries
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect()
}

/// Polls until the `nth` save (from 1) of `child` in `run` is under way,
/// then sleeps `delay` and SIGKILLs it (it may have finished by then).
fn kill_in_save(child: &mut Child, run: &Path, nth: usize, delay: Duration) {
    let mut seen = std::collections::BTreeSet::new();
    while seen.len() < nth && child.try_wait().unwrap().is_none() {
        seen.extend(in_flight(run).into_iter().filter(|n| n.contains(".tmp-")));
        std::thread::sleep(Duration::from_micros(500));
    }
    std::thread::sleep(delay);
    let _ = child.kill();
}

fn manifest_of(dir: &Path) -> Manifest {
    manifest::read(dir)
        .unwrap()
        .unwrap_or_else(|| panic!("{} has no manifest", dir.display()))
}

/// `(step, loss)` of every metrics line; every line must parse.
fn losses(run: &Path) -> Vec<(usize, f64)> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert!(text.ends_with('\n'), "a torn last line:\n{text}");
    text.lines()
        .map(|l| {
            let m: MetricsLine = serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}"));
            (m.step, m.loss)
        })
        .collect()
}

/// `run` ended exactly as the reference: the same checkpoints, file for file
/// (SHA-256), the same metrics, and no leftovers of interrupted saves.
fn assert_like_reference(run: &Path, what: &str) {
    let r = reference();
    for name in all_checkpoints() {
        assert_eq!(
            manifest_of(&ck(run, &name)),
            manifest_of(&ck(&r.run, &name)),
            "{what}: checkpoint {name} differs from the uninterrupted run's"
        );
    }
    let mut left: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    let mut want = all_checkpoints();
    want.sort();
    assert_eq!(left, want, "{what}: leftovers");
    assert_eq!(losses(run), losses(&r.run), "{what}: metrics");
}

/// The newest checkpoint a killed run left visible.
fn newest(run: &Path) -> Option<PathBuf> {
    std::iter::once("last".to_string())
        .chain((1..STEPS).rev().map(step))
        .map(|n| ck(run, &n))
        .find(|p| p.exists())
}

/// Where a user resumes a killed run: the checkpoint of the last complete
/// metrics line's step, else the newest before it (`None`: from scratch).
fn resume_point(run: &Path) -> Option<PathBuf> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap_or_default();
    let logged = text
        .lines()
        .filter_map(|l| serde_json::from_str::<MetricsLine>(l).ok())
        .map(|m| m.step)
        .last()?;
    (1..=logged)
        .rev()
        .map(|s| ck(run, &if s == STEPS { "last".into() } else { step(s) }))
        .find(|p| p.exists())
}

/// Resumes a killed run (from scratch with `--force` when it left no
/// checkpoint) and checks it ends like the reference.
fn resume_and_check(run: &Path, what: &str) {
    let r = reference();
    let out = match resume_point(run) {
        Some(from) => train(&r.cfg, run, &["--resume", from.to_str().unwrap()]).output(),
        None => train(&r.cfg, run, &["--force"]).output(),
    };
    ok(out.unwrap());
    assert_like_reference(run, what);
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), &dst).unwrap();
        }
    }
}

#[test]
fn killed_at_random_instants_of_many_saves_resume_bit_identically() {
    let r = reference();
    let tmp = tempfile::tempdir().unwrap();
    let mut rng = vadf_api::rng::seeded(2024);
    let mut hit = 0;
    for i in 0..10 {
        // even: a fresh run; odd: resumed from step 2 over a complete run,
        // so that every save replaces a checkpoint
        let run = tmp.path().join(format!("random-{i}"));
        let from = ck(&run, &step(2));
        let mut args = vec![];
        if i % 2 == 1 {
            copy_tree(&r.run, &run);
            args = vec!["--resume", from.to_str().unwrap()];
        }
        let mut child = train(&r.cfg, &run, &args)
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        let nth = rng.random_range(1..=STEPS - 2);
        let delay = Duration::from_micros(rng.random_range(0..5 * PAUSE_MS * 1000));
        kill_in_save(&mut child, &run, nth, delay);
        let status = child.wait().unwrap();
        let left = in_flight(&run);
        hit += usize::from(!left.is_empty());
        let what = format!("{status} {delay:?} into save {nth}, leaving {left:?}");
        eprintln!("{what}");
        resume_and_check(&run, &what);
    }
    eprintln!("{hit} of 10 kills interrupted a save");
    assert!(
        hit > 0,
        "no kill landed inside a save: the test tested nothing"
    );
}

/// `vadf train ARGS` into `run` with the crash hook at `at`: it must die by SIGKILL.
fn crash(run: &Path, args: &[&str], at: &str) {
    let status = train(&reference().cfg, run, args)
        .env("VADF_TEST_CRASH_AT", at)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert_eq!(status.signal(), Some(9), "{at}: not killed: {status}");
}

/// A complete run resumed from step `from`, so that every save replaces a
/// checkpoint, killed at `point` of the save of `target`; then resumed from
/// that very checkpoint (`moved-aside` left it missing with its old copy
/// aside: loading puts it back).
fn crash_replacing(dir: &Path, point: &str, from: usize, target: &str) {
    let what = format!("{point}@{target}, replacing");
    let run = dir.join(format!("{point}-{target}"));
    copy_tree(&reference().run, &run);
    let from = ck(&run, &step(from));
    crash(
        &run,
        &["--resume", from.to_str().unwrap()],
        &format!("{point}@{target}"),
    );
    let interrupted = ck(&run, target);
    assert_eq!(interrupted.exists(), point != "moved-aside", "{what}");
    let args = ["--resume", interrupted.to_str().unwrap()];
    ok(train(&reference().cfg, &run, &args).output().unwrap());
    assert_like_reference(&run, &what);
}

#[test]
fn killed_at_every_crash_point_of_a_save_resume_bit_identically() {
    if !cfg!(debug_assertions) {
        eprintln!("the crash-point hook exists in debug builds only; skipped");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let mut points = vec!["checkpoint-partial"];
    points.extend(
        vadf_api::atomic::CRASH_POINTS
            .iter()
            .filter(|p| **p != "file-written"),
    );
    for point in points {
        crash_replacing(tmp.path(), point, 2, &step(4));
        crash_replacing(tmp.path(), point, 6, "last");
        if point == "moved-aside" {
            continue; // a first save has nothing to move aside
        }
        let run = tmp.path().join(format!("{point}-first"));
        crash(&run, &[], &format!("{point}@{}", step(4)));
        let got = newest(&run);
        assert!(
            got.as_ref()
                .is_some_and(|p| p.ends_with(step(3)) || p.ends_with(step(4))),
            "{point}: {got:?}"
        );
        resume_and_check(&run, &format!("{point}@{}, first save", step(4)));
    }
    // Files: the metrics rewrite of a resume, the summary at the end.
    let run = tmp.path().join("metrics-rewrite");
    copy_tree(&reference().run, &run);
    let from = ck(&run, &step(4));
    crash(
        &run,
        &["--resume", from.to_str().unwrap()],
        "file-written@metrics.jsonl",
    );
    assert_eq!(losses(&run), losses(&reference().run), "metrics kept whole");
    resume_and_check(&run, "file-written@metrics.jsonl");
    let run = tmp.path().join("summary");
    crash(&run, &[], "file-written@summary.json");
    resume_and_check(&run, "file-written@summary.json");
}

#[test]
fn a_run_directory_with_a_run_in_it_is_refused_unless_resume_or_force() {
    let r = reference();
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("again");
    copy_tree(&r.run, &run);
    let before = manifest_of(&ck(&run, "last"));
    let e = stderr_of(&train(&r.cfg, &run, &[]).output().unwrap());
    assert!(
        e.contains("not empty") && e.contains("--resume") && e.contains("--force"),
        "{e}"
    );
    assert_eq!(manifest_of(&ck(&run, "last")), before, "untouched");
    let e = stderr_of(
        &train(&r.cfg, &run, &["--force", "--resume", "x"])
            .output()
            .unwrap(),
    );
    assert!(e.contains("cannot be used with"), "{e}");
    // --force starts over: the same run again, nothing of the old one mixed in
    std::fs::create_dir_all(ck(&run, &step(99))).unwrap();
    let events = |dir: &std::path::Path| {
        std::fs::read_dir(dir)
            .unwrap()
            .filter(|e| {
                let n = e.as_ref().unwrap().file_name();
                n.to_string_lossy().starts_with("events.out.tfevents.")
            })
            .count()
    };
    assert_eq!(events(&run), 1, "the first run's TensorBoard events");
    ok(train(&r.cfg, &run, &["--force"]).output().unwrap());
    assert_like_reference(&run, "--force");
    assert_eq!(events(&run), 1, "--force removes the old run's events too");
}

#[test]
fn a_run_name_that_leaves_runs_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("bad.toml");
    std::fs::write(&cfg, CONFIG.replace("\"crash-tiny\"", "\"../escaped\"")).unwrap();
    let out = vadf()
        .current_dir(tmp.path())
        .arg("train")
        .arg(&cfg)
        .output()
        .unwrap();
    let e = stderr_of(&out);
    assert!(e.contains("`name`") && e.contains("one folder name"), "{e}");
    assert!(!tmp.path().join("escaped").exists());
}

#[test]
fn a_flipped_byte_in_a_checkpoint_is_refused_naming_the_file() {
    let r = reference();
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("flipped");
    copy_tree(&r.run, &run);
    let from = ck(&run, &step(4));
    let file = from.join("trainer_state.safetensors");
    let mut bytes = std::fs::read(&file).unwrap();
    let at = bytes.len() - 3;
    bytes[at] ^= 0x10;
    std::fs::write(&file, bytes).unwrap();
    let out = train(&r.cfg, &run, &["--resume", from.to_str().unwrap()])
        .output()
        .unwrap();
    let e = stderr_of(&out);
    assert!(
        e.contains(file.to_str().unwrap()) && e.contains("SHA-256") && e.contains("corrupt"),
        "{e}"
    );
}
