//! The VADF runtime: config composition, dynamic plugin loading, training,
//! rollouts and reports. The `vadf` binary is a thin CLI over this library.
#![warn(missing_docs)]

pub mod bench;
pub mod bench_aln;
pub mod bench_hvts;
pub mod checkpoint;
pub mod config;
pub mod demo;
pub mod dynamic;
pub mod ema;
pub mod eval;
pub mod import;
pub mod inspect;
pub mod plots;
mod plugins_linked;
pub mod policy;
pub mod report;
pub mod rollout;
pub mod run;
pub mod trainer;

pub use config::{Composition, RunConfig};

/// Formats an error with its chain of causes, one line.
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(c) = src {
        let c_s = c.to_string();
        if !s.contains(&c_s) {
            s.push_str(": ");
            s.push_str(&c_s);
        }
        src = c.source();
    }
    s
}

/// Renders the registry as a table for `vadf plugins`.
pub fn plugins_table(registry: &vadf_api::Registry) -> String {
    let rows: Vec<[String; 4]> = registry
        .list()
        .into_iter()
        .map(|r| {
            [
                r.entry.kind().to_string(),
                r.entry.name.to_string(),
                r.origin.to_string(),
                r.entry.description.to_string(),
            ]
        })
        .collect();
    let head = ["KIND", "NAME", "ORIGIN", "DESCRIPTION"].map(String::from);
    let mut w = [0usize; 4];
    for row in std::iter::once(&head).chain(rows.iter()) {
        for (i, c) in row.iter().enumerate() {
            w[i] = w[i].max(c.chars().count());
        }
    }
    let mut out = String::new();
    for row in std::iter::once(&head).chain(rows.iter()) {
        let line = format!(
            "{:<w0$}  {:<w1$}  {:<w2$}  {}",
            row[0],
            row[1],
            row[2],
            row[3],
            w0 = w[0],
            w1 = w[1],
            w2 = w[2]
        );
        out.push_str(line.trim_end());
        out.push('\n');
    }
    if rows.is_empty() {
        out.push_str("(no plugins registered)\n");
    }
    out
}
