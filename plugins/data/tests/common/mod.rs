//! Shared helpers of the vadf-data tests.
#![allow(dead_code)]
use std::path::{Path, PathBuf};

/// `tests/fixtures/data` of the repository.
pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/data")
}

/// What `tools/make_data_fixtures.py` wrote.
pub fn expected() -> serde_json::Value {
    let p = fixtures().join("expected.json");
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap()
}

/// Rows of a nested JSON array, each flattened.
pub fn rows(v: &serde_json::Value) -> Vec<Vec<f32>> {
    fn flat(v: &serde_json::Value, out: &mut Vec<f32>) {
        match v {
            serde_json::Value::Array(a) => a.iter().for_each(|x| flat(x, out)),
            x => out.push(x.as_f64().unwrap() as f32),
        }
    }
    v.as_array()
        .unwrap()
        .iter()
        .map(|r| {
            let mut o = Vec::new();
            flat(r, &mut o);
            o
        })
        .collect()
}

/// Recursive copy of a directory.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), &t).unwrap();
        }
    }
}

/// The full error chain as one string.
pub fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(x) = src {
        s.push_str(": ");
        s.push_str(&x.to_string());
        src = x.source();
    }
    s
}
