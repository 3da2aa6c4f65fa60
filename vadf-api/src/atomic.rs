//! Crash-safe writes: a `kill -9` (or any crash) at any instant leaves the
//! old or the new content under the target name, never a torn one.
//!
//! - a file: [`write_atomic`] writes `.<name>.tmp-<pid>-<n>` next to it,
//!   fsyncs, renames it over the target and fsyncs the folder;
//! - a directory: the caller fills a [`temp_sibling`] and [`sync_tree`]s it,
//!   then [`commit_dir`] moves an existing target aside to
//!   `.<name>.old-<pid>-<n>`, renames the new one into place, fsyncs the
//!   folder and removes the old one.
//!
//! A crash can leave those siblings behind; [`recover`] (every writer calls it
//! first, readers should too) puts a moved-aside target back when the target
//! is missing and removes the rest, but only those of processes that are no
//! longer alive (the pid is in the name), so a save in progress elsewhere is
//! left alone.
//!
//! Test hook: in debug builds (`debug_assertions`, what `cargo test` builds)
//! `VADF_TEST_CRASH_AT=<point>` or `<point>@<name>` makes the process SIGKILL
//! itself when a save reaches `<point>` (of a target named `<name>`), so tests
//! can stop a save at each step of the protocol, and
//! `VADF_TEST_CRASH_PAUSE_MS=<ms>` sleeps at every point, so that kills at
//! random instants land inside saves. [`CRASH_POINTS`] lists the points of
//! this module; release builds ignore both variables.
use std::fs;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{Result, VadfError};

/// The crash points of this module, in protocol order: `file-written` (a
/// file's temp written and synced, not renamed), `dir-written` (a directory's
/// temp complete, nothing moved), `moved-aside` (the old target moved aside,
/// the new one not yet in place), `committed` (the new one in place, the old
/// one not yet removed).
pub const CRASH_POINTS: [&str; 4] = ["file-written", "dir-written", "moved-aside", "committed"];

/// The test hook (see the module docs): sleeps `VADF_TEST_CRASH_PAUSE_MS`,
/// then SIGKILLs this process when `VADF_TEST_CRASH_AT` names `point`
/// (optionally `@` the file name of `target`). Does nothing in release builds.
pub fn crash_point(point: &str, target: &Path) {
    #[cfg(debug_assertions)]
    if let Some(ms) = std::env::var("VADF_TEST_CRASH_PAUSE_MS")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        std::thread::sleep(std::time::Duration::from_millis(ms));
    }
    #[cfg(debug_assertions)]
    if let Ok(want) = std::env::var("VADF_TEST_CRASH_AT") {
        let name = target.file_name().map(|n| n.to_string_lossy());
        let hit = match want.split_once('@') {
            Some((p, n)) => p == point && name.as_deref() == Some(n),
            None => want == point,
        };
        if hit {
            kill_self();
        }
    }
    let _ = (point, target);
}

/// SIGKILL to this process (abort where there are no signals): what a
/// `kill -9` leaves, no destructor or buffer flush runs.
#[cfg(debug_assertions)]
fn kill_self() -> ! {
    #[cfg(unix)]
    // SAFETY: kill(2) on our own pid; no memory is involved.
    unsafe {
        libc::kill(libc::getpid(), libc::SIGKILL);
    }
    std::process::abort()
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> VadfError + '_ {
    move |e| VadfError::io(path, e)
}

/// The folder and file name of `target` (`.` when it has no folder).
fn split(target: &Path) -> Result<(&Path, String)> {
    let name = target
        .file_name()
        .ok_or_else(|| {
            VadfError::invalid("path", format!("{} has no file name", target.display()))
        })?
        .to_string_lossy()
        .into_owned();
    let parent = target
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    Ok((parent, name))
}

/// A free sibling `.<name>.<what>-<pid>-<n>` of `target` (`what` is `tmp` or `old`).
fn sibling(target: &Path, what: &str) -> Result<PathBuf> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let (parent, name) = split(target)?;
    loop {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let p = parent.join(format!(".{name}.{what}-{}-{n}", std::process::id()));
        if fs::symlink_metadata(&p).is_err() {
            return Ok(p);
        }
    }
}

/// A free temporary path next to `target` (not created), named so that
/// [`recover`] can clean it up after a crash.
pub fn temp_sibling(target: &Path) -> Result<PathBuf> {
    sibling(target, "tmp")
}

/// Fsyncs a directory (its entries: creations, renames, removals).
pub fn sync_dir(dir: &Path) -> Result<()> {
    fs::File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(io(dir))
}

/// Fsyncs every file and folder under `dir`, and `dir` itself.
pub fn sync_tree(dir: &Path) -> Result<()> {
    for e in fs::read_dir(dir).map_err(io(dir))? {
        let p = e.map_err(io(dir))?.path();
        let meta = fs::symlink_metadata(&p).map_err(io(&p))?;
        if meta.is_dir() {
            sync_tree(&p)?;
        } else if meta.is_file() {
            fs::File::open(&p)
                .and_then(|f| f.sync_all())
                .map_err(io(&p))?;
        }
    }
    sync_dir(dir)
}

/// Writes `bytes` to `path` crash-safely (temp file, fsync, rename, fsync of
/// the folder), creating the folder; stale temps of dead writers go first.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let (parent, _) = split(path)?;
    fs::create_dir_all(parent).map_err(io(parent))?;
    recover(path)?;
    let tmp = temp_sibling(path)?;
    let res = fs::File::create(&tmp)
        .and_then(|mut f| f.write_all(bytes).and_then(|_| f.sync_all()))
        .map_err(io(&tmp));
    if let Err(e) = res {
        let _ = fs::remove_file(&tmp);
        return Err(e);
    }
    crash_point("file-written", path);
    if let Err(e) = fs::rename(&tmp, path) {
        let _ = fs::remove_file(&tmp);
        return Err(VadfError::io(path, e));
    }
    sync_dir(parent)
}

/// Puts the complete, synced directory `tmp` (a [`temp_sibling`] of `target`)
/// in place of `target`: an existing target is moved aside first and removed
/// once the new one is in place (module docs). On an error the old target is
/// put back.
pub fn commit_dir(tmp: &Path, target: &Path) -> Result<()> {
    let (parent, _) = split(target)?;
    crash_point("dir-written", target);
    let aside = if fs::symlink_metadata(target).is_ok() {
        let a = sibling(target, "old")?;
        fs::rename(target, &a).map_err(io(target))?;
        crash_point("moved-aside", target);
        Some(a)
    } else {
        None
    };
    if let Err(e) = fs::rename(tmp, target) {
        if let Some(a) = &aside {
            let _ = fs::rename(a, target);
        }
        return Err(VadfError::io(target, e));
    }
    crash_point("committed", target);
    sync_dir(parent)?;
    if let Some(a) = aside {
        fs::remove_dir_all(&a).map_err(io(&a))?;
        sync_dir(parent)?;
    }
    Ok(())
}

/// What [`recover`] did.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Recovered {
    /// The moved-aside copy put back in place of a missing target.
    pub restored: Option<PathBuf>,
    /// The leftovers of dead writers removed.
    pub removed: Vec<PathBuf>,
}

/// A crash leftover next to a target: its path, whether it is a moved-aside
/// old target (else a temp), and the pid that made it.
struct Leftover {
    path: PathBuf,
    old: bool,
    pid: u32,
}

/// Parses `.<name>.tmp-<pid>-<n>` / `.<name>.old-<pid>-<n>`: the target name,
/// whether it is `old`, and the pid.
fn parse_leftover(file: &str) -> Option<(&str, bool, u32)> {
    let rest = file.strip_prefix('.')?;
    let (name, tail, old) = match (rest.rfind(".tmp-"), rest.rfind(".old-")) {
        (Some(t), o) if o.is_none_or(|o| t > o) => (&rest[..t], &rest[t + 5..], false),
        (_, Some(o)) => (&rest[..o], &rest[o + 5..], true),
        _ => return None,
    };
    let (pid, n) = tail.split_once('-')?;
    n.parse::<u64>().ok()?;
    let pid = pid.parse::<u32>().ok().filter(|&p| p > 0)?;
    (!name.is_empty()).then_some((name, old, pid))
}

/// Whether process `pid` exists (a zombie counts); `true` where that cannot
/// be told, so nothing of a live writer is ever removed.
fn pid_alive(pid: u32) -> bool {
    #[cfg(unix)]
    {
        let Ok(p) = libc::pid_t::try_from(pid) else {
            return true;
        };
        // SAFETY: signal 0 only checks that the process exists.
        let r = unsafe { libc::kill(p, 0) };
        r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
    }
    #[cfg(not(unix))]
    {
        let _ = pid;
        true
    }
}

/// Recovers `target` from a save that a crash cut short (module docs): when
/// it is missing, the newest moved-aside copy of a dead writer is put back;
/// the other temps and old copies of dead writers are removed.
pub fn recover(target: &Path) -> Result<Recovered> {
    recover_with(target, &pid_alive)
}

fn leftovers(target: &Path, alive: &dyn Fn(u32) -> bool) -> Result<Vec<Leftover>> {
    let (parent, name) = split(target)?;
    let entries = match fs::read_dir(parent) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(VadfError::io(parent, e)),
    };
    let mut out = Vec::new();
    for e in entries {
        let e = e.map_err(io(parent))?;
        let file = e.file_name().to_string_lossy().into_owned();
        if let Some((n, old, pid)) = parse_leftover(&file) {
            if n == name && !alive(pid) {
                out.push(Leftover {
                    path: e.path(),
                    old,
                    pid,
                });
            }
        }
    }
    Ok(out)
}

fn modified(p: &Path) -> std::time::SystemTime {
    fs::symlink_metadata(p)
        .and_then(|m| m.modified())
        .unwrap_or(std::time::UNIX_EPOCH)
}

/// Removes a file or directory; already gone (another process recovering
/// the same target) is fine.
fn remove(p: &Path) -> Result<()> {
    let r = match fs::symlink_metadata(p) {
        Ok(m) if m.is_dir() => fs::remove_dir_all(p),
        Ok(_) => fs::remove_file(p),
        Err(e) => Err(e),
    };
    match r {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(VadfError::io(p, e)),
        _ => Ok(()),
    }
}

fn recover_with(target: &Path, alive: &dyn Fn(u32) -> bool) -> Result<Recovered> {
    if target.file_name().is_none() {
        return Ok(Recovered::default()); // `.` or `..`: no siblings of its own
    }
    let mut left = leftovers(target, alive)?;
    let mut done = Recovered::default();
    if left.is_empty() {
        return Ok(done);
    }
    if fs::symlink_metadata(target).is_err() {
        let newest = left
            .iter()
            .enumerate()
            .filter(|(_, l)| l.old)
            .max_by_key(|(_, l)| (modified(&l.path), l.pid))
            .map(|(i, _)| i);
        if let Some(i) = newest {
            let l = left.swap_remove(i);
            match fs::rename(&l.path, target) {
                Ok(()) => done.restored = Some(l.path),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(VadfError::io(target, e)),
            }
        }
    }
    for l in left {
        remove(&l.path)?;
        done.removed.push(l.path);
    }
    sync_dir(split(target)?.0)?;
    Ok(done)
}

/// [`recover`]s every target in `dir` that has leftovers next to it (e.g. a
/// run's `checkpoints/` folder at start).
pub fn recover_children(dir: &Path) -> Result<Vec<Recovered>> {
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(VadfError::io(dir, e)),
    };
    let mut names = std::collections::BTreeSet::new();
    for e in entries {
        let file = e
            .map_err(io(dir))?
            .file_name()
            .to_string_lossy()
            .into_owned();
        if let Some((name, _, _)) = parse_leftover(&file) {
            names.insert(name.to_string());
        }
    }
    let mut out = Vec::new();
    for name in names {
        let r = recover(&dir.join(name))?;
        if r != Recovered::default() {
            out.push(r);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dead(_: u32) -> bool {
        false
    }

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    /// A checkpoint-like directory holding `content` in `f`.
    fn dir_with(p: &Path, content: &str) {
        fs::create_dir_all(p).unwrap();
        fs::write(p.join("f"), content).unwrap();
    }

    #[test]
    fn leftover_names_parse_back_to_target_and_pid() {
        assert_eq!(parse_leftover(".last.tmp-12-0"), Some(("last", false, 12)));
        assert_eq!(
            parse_leftover(".a.tmp-x.old-7-3"),
            Some(("a.tmp-x", true, 7))
        );
        assert_eq!(
            parse_leftover(".s.toml.tmp-5-9"),
            Some(("s.toml", false, 5))
        );
        for bad in [
            "last",
            ".last",
            ".last.tmp-",
            ".last.tmp-0-1",
            ".last.old-3",
            ".tmp-3-1",
        ] {
            assert_eq!(parse_leftover(bad), None, "{bad}");
        }
        let t = sibling(Path::new("/x/ck"), "old").unwrap();
        let f = t.file_name().unwrap().to_str().unwrap();
        assert_eq!(parse_leftover(f), Some(("ck", true, std::process::id())));
    }

    #[test]
    fn every_crash_point_of_a_directory_swap_recovers_to_old_or_new() {
        // The on-disk state a crash leaves after each step of commit_dir,
        // replayed by hand; recovery must leave exactly one complete target.
        for step in 0..4 {
            let d = tempfile::tempdir().unwrap();
            let target = d.path().join("last");
            dir_with(&target, "old");
            let tmp = temp_sibling(&target).unwrap();
            dir_with(&tmp, "new");
            let aside = sibling(&target, "old").unwrap();
            if step >= 1 {
                fs::rename(&target, &aside).unwrap(); // moved-aside
            }
            if step >= 2 {
                fs::rename(&tmp, &target).unwrap(); // committed
            }
            if step >= 3 {
                fs::remove_dir_all(&aside).unwrap(); // done
            }
            // a live writer's leftovers are never touched
            let live = recover(&target).unwrap();
            assert_eq!(live, Recovered::default(), "step {step}");
            let r = recover_with(&target, &dead).unwrap();
            let got = fs::read_to_string(target.join("f")).unwrap();
            let want = if step >= 2 { "new" } else { "old" };
            assert_eq!(got, want, "step {step}");
            assert_eq!(r.restored.is_some(), step == 1, "step {step}");
            assert_eq!(names(d.path()), ["last"], "step {step}");
        }
    }

    #[test]
    fn recovery_keeps_other_targets_and_live_writers() {
        let d = tempfile::tempdir().unwrap();
        let a = d.path().join("a");
        dir_with(&d.path().join(".a.old-77-0"), "a");
        dir_with(&d.path().join(".b.tmp-77-0"), "b");
        fs::write(d.path().join(".a.tmp-78-1"), "torn").unwrap();
        dir_with(&d.path().join(".a.old-79-0"), "live");
        let alive = |p: u32| p == 79;
        let r = recover_with(&a, &alive).unwrap();
        assert_eq!(fs::read_to_string(a.join("f")).unwrap(), "a");
        assert_eq!(r.removed.len(), 1);
        assert_eq!(names(d.path()), [".a.old-79-0", ".b.tmp-77-0", "a"]);
        // recover_children, with the real liveness check: a pid above
        // Linux's limit (2^22) cannot exist, ours is alive
        fs::remove_dir_all(d.path().join(".a.old-79-0")).unwrap();
        fs::remove_dir_all(d.path().join(".b.tmp-77-0")).unwrap();
        dir_with(&d.path().join(".b.tmp-4194999-0"), "b");
        let ours = format!(".a.old-{}-0", std::process::id());
        dir_with(&d.path().join(&ours), "ours");
        let all = recover_children(d.path()).unwrap();
        assert_eq!(all.len(), 1, "{all:?}");
        assert_eq!(names(d.path()), [ours.as_str(), "a"]);
    }

    #[test]
    fn commit_and_write_replace_and_leave_nothing_behind() {
        let d = tempfile::tempdir().unwrap();
        let target = d.path().join("ck");
        for content in ["one", "two"] {
            let tmp = temp_sibling(&target).unwrap();
            dir_with(&tmp, content);
            sync_tree(&tmp).unwrap();
            commit_dir(&tmp, &target).unwrap();
            assert_eq!(fs::read_to_string(target.join("f")).unwrap(), content);
        }
        let f = d.path().join("sub/table.toml");
        fs::create_dir_all(d.path().join("sub")).unwrap();
        fs::write(d.path().join("sub/.table.toml.tmp-4194999-3"), "stale").unwrap();
        write_atomic(&f, b"x = 1\n").unwrap();
        write_atomic(&f, b"x = 2\n").unwrap();
        assert_eq!(fs::read_to_string(&f).unwrap(), "x = 2\n");
        assert_eq!(names(d.path()), ["ck", "sub"]);
        assert_eq!(names(&d.path().join("sub")), ["table.toml"]);
        // a failed commit (the temp is gone) puts the old target back
        let e = commit_dir(&d.path().join(".ck.tmp-1-1"), &target).unwrap_err();
        assert!(e.to_string().contains("ck"), "{e}");
        assert_eq!(fs::read_to_string(target.join("f")).unwrap(), "two");
    }
}
