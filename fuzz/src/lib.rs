//! What the fuzz targets share: a scratch folder per process, and file trees
//! made of a committed fixture with some files replaced by fuzz input.
use std::path::{Path, PathBuf};

/// Lets the code under test catch panics: libfuzzer-sys's panic hook aborts
/// on every panic, even one the reader catches and turns into an error (as
/// vadf-data does around the `parquet` crate). With the default hook back, a
/// panic that reaches the target still aborts (libfuzzer-sys catches it at
/// the boundary), so only panics nothing handled are crashes.
pub fn caught_panics_are_errors() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = std::panic::take_hook();
        std::panic::set_hook(Box::new(|info| {
            eprintln!("(a panic, caught or not: {info})");
        }));
    });
}

/// The repository's data fixtures (`tests/fixtures/data`).
pub fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures/data")
        .join(rel)
}

/// A folder of this process for the files a target writes (in memory under
/// /dev/shm where there is one), emptied by the caller as it needs.
pub fn scratch(name: &str) -> PathBuf {
    let base = if Path::new("/dev/shm").is_dir() {
        PathBuf::from("/dev/shm")
    } else {
        std::env::temp_dir()
    };
    let dir = base.join(format!("vadf-fuzz-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

/// Splits fuzz input into file replacements: each entry is one byte (which
/// of `files`, modulo their number), a little-endian u16 length, then that
/// many bytes of content (fewer when the input ends). The empty input
/// replaces nothing.
pub fn replacements<'a>(data: &'a [u8], files: &[&'a str]) -> Vec<(&'a str, &'a [u8])> {
    let mut out = Vec::new();
    let mut rest = data;
    while rest.len() >= 3 && !files.is_empty() {
        let which = files[rest[0] as usize % files.len()];
        let len = u16::from_le_bytes([rest[1], rest[2]]) as usize;
        let body = &rest[3..];
        let take = len.min(body.len());
        out.push((which, &body[..take]));
        rest = &body[take..];
    }
    out
}

/// A fixture tree held in memory: its files, relative and sorted (what
/// [`replacements`] indexes), with their contents.
pub struct Tree {
    files: Vec<(String, Vec<u8>)>,
}

impl Tree {
    /// Reads the fixture tree at `src`.
    pub fn read(src: &Path) -> Tree {
        fn walk(root: &Path, dir: &Path, out: &mut Vec<(String, Vec<u8>)>) {
            for e in std::fs::read_dir(dir).expect("read the fixture") {
                let p = e.expect("fixture entry").path();
                if p.is_dir() {
                    walk(root, &p, out);
                } else {
                    let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                    out.push((rel, std::fs::read(&p).expect("read a fixture file")));
                }
            }
        }
        let mut files = Vec::new();
        walk(src, src, &mut files);
        files.sort();
        Tree { files }
    }

    /// Its files' relative paths.
    pub fn names(&self) -> Vec<&str> {
        self.files.iter().map(|(n, _)| n.as_str()).collect()
    }

    /// Recreates `dst` as this tree with the files named by `data` (see
    /// [`replacements`]) holding the fuzz input instead.
    pub fn write(&self, dst: &Path, data: &[u8]) {
        let _ = std::fs::remove_dir_all(dst);
        let names = self.names();
        let replaced = replacements(data, &names);
        for (rel, body) in &self.files {
            let to = dst.join(rel);
            std::fs::create_dir_all(to.parent().unwrap()).expect("create a folder");
            // The last replacement of a file wins, as if written in turn.
            let body = replaced
                .iter()
                .rev()
                .find(|(r, _)| r == rel)
                .map_or(body.as_slice(), |(_, b)| b);
            std::fs::write(&to, body).expect("write a file");
        }
    }
}

/// What a reader returns as `Ok` must hold together: every array agrees with
/// `episode_ends` (the trainer indexes by them), so a buffer that does not is
/// a bug found, reported as a crash.
pub fn check_buffer(b: &vadf_api::EpisodeBuffer) {
    if let Err(e) = b.validate() {
        panic!("a reader returned an inconsistent buffer: {e}");
    }
}
