//! `vadf bench hvts --sweep`: the paper's sensitivity tables on one
//! checkpoint. Every cell is the config's DDPM + HVTS scheduler with other
//! ranges (N_a × N_d grid, at the config's K) or another stage count K (at
//! the config's ranges), planned by the config's oracle into a table of its
//! own, and judged against the same twin as `vadf bench hvts` (the first
//! variant, fixed DDPM-50 with the same noise table) on the same seeds.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use vadf_api::{Result, VadfError};

use super::hvts::{self, checkpoint_list, Role, Verdict};
use crate::report::{self, tables::success_cell, ReportRow};

/// The paper's N_a ranges (an upper end past the policy's longest executable
/// chunk, horizon − n_obs_steps + 1, is clamped to it).
pub const ACTION_RANGES: [[usize; 2]; 3] = [[4, 8], [8, 16], [12, 16]];
/// The paper's N_d ranges.
pub const DENOISE_RANGES: [[usize; 2]; 3] = [[10, 20], [20, 40], [20, 60]];
/// The paper's stage counts.
pub const STAGE_COUNTS: [usize; 4] = [2, 3, 5, 7];
/// N_d ranges for DDIM + HVTS against fixed DDIM-25 (the paper gives none;
/// its DDIM + VADF averages 18.5 steps).
pub const DDIM_DENOISE_RANGES: [[usize; 2]; 3] = [[5, 10], [10, 20], [15, 25]];

/// Which table a cell belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Axis {
    /// DDPM: N_a × N_d at the config's K.
    Grid,
    /// DDPM: K at the config's ranges.
    Stages,
    /// DDIM: N_d at the config's N_a and K, against fixed DDIM-25.
    DdimSteps,
}

/// One cell to run: its ranges, K and table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Plan {
    /// N_a range (clamped).
    pub na: [usize; 2],
    /// N_d range.
    pub nd: [usize; 2],
    /// Stages K.
    pub k: usize,
    /// Its table.
    pub axis: Axis,
}

impl Plan {
    fn noise(&self) -> &'static str {
        if self.axis == Axis::DdimSteps {
            "ddim"
        } else {
            "ddpm"
        }
    }

    fn label(&self) -> String {
        format!(
            "{} + HVTS N_a {}-{} N_d {}-{} K {}",
            self.noise().to_uppercase(),
            self.na[0],
            self.na[1],
            self.nd[0],
            self.nd[1],
            self.k
        )
    }
}

/// One cell of a sensitivity table: what ran, and its verdict.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Its ranges, K and table.
    pub plan: Plan,
    /// The cell's variant against the twin.
    pub verdict: Verdict,
}

/// The sweep's result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Sweep {
    /// Checkpoints evaluated (training seeds; rows are mean ± std over them).
    pub checkpoints: Vec<PathBuf>,
    /// Episodes per cell (the same reset seeds for every cell and the twin).
    pub episodes: usize,
    /// The twin every cell is judged against.
    pub twin: ReportRow,
    /// The longest executable chunk (N_a ranges are clamped to it).
    pub max_action_steps: usize,
    /// The N_a × N_d grid at the config's K, row by row.
    pub grid: Vec<Cell>,
    /// K at the config's ranges.
    pub stages: Vec<Cell>,
    /// DDIM N_d ranges against fixed DDIM-25 (empty when the config has no such variant).
    pub ddim: Vec<Cell>,
    /// The DDIM twin's row, when there is one.
    pub ddim_twin: Option<ReportRow>,
}

fn range_value(r: [usize; 2]) -> toml::Value {
    toml::Value::Array(r.iter().map(|&v| toml::Value::Integer(v as i64)).collect())
}

/// What the sweep runs, the DDPM grid first; `base` = the config's ranges
/// and K, `max_na` = the clamp, `ddim`: whether the DDIM axis runs.
pub fn plans(base: ([usize; 2], [usize; 2], usize), max_na: usize, ddim: bool) -> Vec<Plan> {
    let clamp = |r: [usize; 2]| [r[0].min(max_na), r[1].min(max_na)];
    let mut out = Vec::new();
    for na in ACTION_RANGES {
        for nd in DENOISE_RANGES {
            out.push(Plan {
                na: clamp(na),
                nd,
                k: base.2,
                axis: Axis::Grid,
            });
        }
    }
    for k in STAGE_COUNTS {
        out.push(Plan {
            na: base.0,
            nd: base.1,
            k,
            axis: Axis::Stages,
        });
    }
    if ddim {
        for nd in DDIM_DENOISE_RANGES {
            out.push(Plan {
                na: base.0,
                nd,
                k: base.2,
                axis: Axis::DdimSteps,
            });
        }
    }
    out
}

/// The config's HVTS ranges and K (`sched`, the top-level scheduler), and
/// the longest executable chunk, horizon − n_obs_steps + 1.
fn base_of(t: &toml::Table, sched: &toml::Table) -> (([usize; 2], [usize; 2], usize), usize) {
    let int = |v: Option<&toml::Value>| {
        v.and_then(|x| x.as_integer())
            .and_then(|x| usize::try_from(x).ok())
    };
    let policy = t.get("policy").and_then(|p| p.as_table());
    let (horizon, n_obs) = (
        int(policy.and_then(|p| p.get("horizon"))).unwrap_or(16),
        int(policy.and_then(|p| p.get("n_obs_steps"))).unwrap_or(2),
    );
    let max_na = (horizon + 1).saturating_sub(n_obs).max(1);
    let range = |key: &str, default: [usize; 2]| -> [usize; 2] {
        let r = sched
            .get("ranges")
            .and_then(|r| r.get(key))
            .and_then(|r| r.as_array());
        match r
            .map(|a| a.iter().map(|v| int(Some(v))).collect::<Vec<_>>())
            .as_deref()
        {
            Some([Some(a), Some(b)]) => [*a, *b],
            _ => default,
        }
    };
    let base = (
        range("n_action_steps", [8, 16.min(max_na)]),
        range("n_denoise_steps", [20, 40]),
        int(sched.get("n_stages")).unwrap_or(5),
    );
    (base, max_na)
}

/// The config's eval variants replaced by the twin and one HVTS variant per
/// cell, each planning into `tables/` under `out`; returns the cells.
fn sweep_variants(t: &mut toml::Table, out: &Path) -> Result<Vec<Plan>> {
    let bad = |key: &str, m: &str| VadfError::invalid(key, m.to_string());
    let sched = t
        .get("scheduler")
        .and_then(|s| s.as_table())
        .filter(|s| s.get("kind").and_then(|k| k.as_str()) == Some("hvts"))
        .cloned()
        .ok_or_else(|| {
            bad(
                "[scheduler]",
                "the sweep varies the top-level scheduler, which must be `kind = \"hvts\"`",
            )
        })?;
    let (base, max_na) = base_of(t, &sched);
    let configured: Vec<toml::Table> = t
        .get("eval")
        .and_then(|e| e.get("variants"))
        .and_then(|v| v.as_array())
        .map(|v| v.iter().filter_map(|x| x.as_table().cloned()).collect())
        .unwrap_or_default();
    let twin = configured.first().cloned().ok_or_else(|| {
        bad(
            "[[eval.variants]]",
            "the first variant (the twin, fixed DDPM-50) is missing",
        )
    })?;
    let int = |v: Option<&toml::Value>| {
        v.and_then(|x| x.as_integer())
            .and_then(|x| usize::try_from(x).ok())
    };
    // The DDIM twin: the config's fixed DDIM-25 variant, if it has one.
    let ddim_twin = configured.iter().find(|v| {
        let sched = v.get("scheduler").and_then(|s| s.as_table());
        v.get("noise")
            .and_then(|n| n.get("kind"))
            .and_then(|k| k.as_str())
            == Some("ddim")
            && sched.and_then(|s| s.get("kind")).and_then(|k| k.as_str()) == Some("fixed")
            && int(sched.and_then(|s| s.get("n_denoise_steps"))) == hvts::twin_steps("ddim")
    });
    let names = sched
        .get("oracle")
        .and_then(|o| o.get("stage_names"))
        .and_then(|n| n.as_array())
        .map(|a| a.len());
    let plans = plans(base, max_na, ddim_twin.is_some());
    let mut list = vec![toml::Value::Table(twin.clone())];
    list.extend(ddim_twin.cloned().map(toml::Value::Table));
    let mut seen = std::collections::HashSet::new();
    for p in &plans {
        if !seen.insert(p.label()) {
            continue; // a K-axis cell that is also a grid cell runs once
        }
        let noise = if p.axis == Axis::DdimSteps {
            ddim_twin
        } else {
            Some(&twin)
        };
        let noise = noise.and_then(|v| v.get("noise"));
        list.push(toml::Value::Table(cell_variant(p, out, names, noise)));
    }
    t.get_mut("eval")
        .and_then(|e| e.as_table_mut())
        .ok_or_else(|| bad("[eval]", "must be a table"))?
        .insert("variants".into(), toml::Value::Array(list));
    Ok(plans)
}

/// The eval variant of cell `p`: the config's scheduler with the cell's
/// ranges and K, planning into `out/tables/`, with the twin's `noise`.
/// `names`: how many stage names the config's oracle has (other K get
/// numbered ones).
fn cell_variant(
    p: &Plan,
    out: &Path,
    names: Option<usize>,
    noise: Option<&toml::Value>,
) -> toml::Table {
    let mut s = toml::Table::new();
    let file = out.join("tables").join(format!(
        "{}_na{}-{}_nd{}-{}_k{}.toml",
        p.noise(),
        p.na[0],
        p.na[1],
        p.nd[0],
        p.nd[1],
        p.k
    ));
    s.insert(
        "table".into(),
        toml::Value::String(file.display().to_string()),
    );
    s.insert("n_stages".into(), toml::Value::Integer(p.k as i64));
    let mut ranges = toml::Table::new();
    ranges.insert("n_action_steps".into(), range_value(p.na));
    ranges.insert("n_denoise_steps".into(), range_value(p.nd));
    s.insert("ranges".into(), toml::Value::Table(ranges));
    if names.is_some_and(|n| n != p.k) {
        let mut o = toml::Table::new();
        let numbered = (1..=p.k)
            .map(|i| toml::Value::String(format!("stage_{i}")))
            .collect();
        o.insert("stage_names".into(), toml::Value::Array(numbered));
        s.insert("oracle".into(), toml::Value::Table(o));
    }
    let mut v = toml::Table::new();
    v.insert("label".into(), toml::Value::String(p.label()));
    if let Some(n) = noise {
        v.insert("noise".into(), n.clone());
    }
    v.insert("scheduler".into(), toml::Value::Table(s));
    v
}

impl Sweep {
    /// The tables as Markdown.
    pub fn markdown(&self) -> String {
        let cell = |c: &Cell| {
            format!(
                "{} · {:.2}× / {:.2}×{}",
                success_cell(&c.verdict.row),
                c.verdict.chunk_speedup,
                c.verdict.episode_speedup,
                if c.verdict.met { "" } else { " (not met)" }
            )
        };
        let mut s = format!(
            "# `vadf bench hvts --sweep`\n\n{}; {} episodes per cell and checkpoint, the same reset seeds for every cell. Each cell: success [95% CI] · speedup per chunk / per episode over the twin `{}` (success {}); \"not met\" as in `vadf bench hvts` (slower than the twin, or significantly less successful). N_a ranges are clamped to the longest executable chunk, {}.\n\n## N_a × N_d\n\n| N_a \\ N_d |",
            checkpoint_list(&self.checkpoints),
            self.episodes,
            self.twin.label,
            success_cell(&self.twin),
            self.max_action_steps
        );
        for nd in DENOISE_RANGES {
            s.push_str(&format!(" [{}, {}] |", nd[0], nd[1]));
        }
        s.push_str(&format!(
            "\n|---|{}\n",
            "---:|".repeat(DENOISE_RANGES.len())
        ));
        for row in self.grid.chunks(DENOISE_RANGES.len()) {
            let na = row[0].plan.na;
            s.push_str(&format!("| [{}, {}] |", na[0], na[1]));
            for c in row {
                s.push_str(&format!(" {} |", cell(c)));
            }
            s.push('\n');
        }
        let axis = |s: &mut String,
                    title: String,
                    key: &str,
                    cells: &[Cell],
                    value: &dyn Fn(&Cell) -> String| {
            s.push_str(&format!(
                "\n## {title}\n\n| {key} | success · speedup per chunk / per episode | mean N_a | mean N_d |\n|---:|---:|---:|---:|\n"
            ));
            for c in cells {
                s.push_str(&format!(
                    "| {} | {} | {:.1} | {:.1} |\n",
                    value(c),
                    cell(c),
                    c.verdict.row.mean_action_steps.mean,
                    c.verdict.row.mean_denoise_steps.mean
                ));
            }
        };
        if let Some(c) = self.stages.first() {
            let title = format!(
                "Stages K (DDPM, N_a [{}, {}], N_d [{}, {}])",
                c.plan.na[0], c.plan.na[1], c.plan.nd[0], c.plan.nd[1]
            );
            axis(&mut s, title, "K", &self.stages, &|c| c.plan.k.to_string());
        }
        match (&self.ddim_twin, self.ddim.first()) {
            (Some(twin), Some(c)) => {
                let title = format!(
                    "DDIM N_d (N_a [{}, {}], K {}) against `{}` (success {})",
                    c.plan.na[0],
                    c.plan.na[1],
                    c.plan.k,
                    twin.label,
                    success_cell(twin)
                );
                axis(&mut s, title, "N_d", &self.ddim, &|c| {
                    format!("[{}, {}]", c.plan.nd[0], c.plan.nd[1])
                });
            }
            _ => s.push_str(
                "\nNo DDIM axis: the config has no fixed DDIM-25 variant to be the twin.\n",
            ),
        }
        s
    }
}

/// Runs the sweep on `checkpoint` with `episodes` per cell, writing
/// `sweep.md`, `sweep.json` and `sweep-heatmap.svg` into `out`.
pub fn bench_sweep(
    config: &Path,
    checkpoints: &[PathBuf],
    episodes: usize,
    out: &Path,
    allow: &vadf_runtime::AllowList,
) -> Result<Sweep> {
    hvts::check_episodes(episodes)?;
    let out = std::path::absolute(out).map_err(|e| VadfError::io(out, e))?;
    let mut planned = Vec::new();
    let comp = hvts::compose(config, episodes, &out, allow, |t| {
        planned = sweep_variants(t, &out)?;
        Ok(())
    })?;
    let (variants, roles) = hvts::variant_roles(&comp)?;
    let started = std::time::Instant::now();
    crate::cli::hvts::plan_all(&comp, 10, true)?;
    let eval = report::evaluate_checkpoints(&comp, checkpoints, &out)?;
    let verdicts = hvts::verdicts(
        &variants,
        &roles,
        &eval.rows,
        &hvts::episodes_by_variant(&eval),
    )?;
    let ddim_twin = (roles.get(1) == Some(&Role::Twin)).then(|| eval.rows[1].clone());
    let mut sweep = Sweep {
        checkpoints: checkpoints.to_vec(),
        episodes,
        twin: eval.rows[0].clone(),
        max_action_steps: planned.iter().map(|p| p.na[1]).max().unwrap_or(0),
        grid: Vec::new(),
        stages: Vec::new(),
        ddim: Vec::new(),
        ddim_twin,
    };
    for p in &planned {
        let name = p.label();
        let verdict = verdicts
            .iter()
            .find(|v| v.label == name)
            .cloned()
            .ok_or_else(|| VadfError::invalid("sweep", format!("no result for `{name}`")))?;
        let c = Cell { plan: *p, verdict };
        match p.axis {
            Axis::Grid => sweep.grid.push(c),
            Axis::Stages => sweep.stages.push(c),
            Axis::DdimSteps => sweep.ddim.push(c),
        }
    }
    let md = format!(
        "{}\nTook {:.1} min (planning and evaluation).\n\n![heat map](sweep-heatmap.svg)\n",
        sweep.markdown(),
        started.elapsed().as_secs_f64() / 60.0
    );
    report::write_text(&out.join("sweep.md"), &md)?;
    report::write_json(&out.join("sweep.json"), &sweep)?;
    write_heatmap(&out.join("sweep-heatmap.svg"), &sweep)?;
    Ok(sweep)
}

/// The N_a × N_d grid as a heat map of the speedup per episode.
fn write_heatmap(path: &Path, sweep: &Sweep) -> Result<()> {
    let rows: Vec<String> = ACTION_RANGES
        .iter()
        .zip(sweep.grid.chunks(DENOISE_RANGES.len()))
        .map(|(_, r)| format!("N_a {}-{}", r[0].plan.na[0], r[0].plan.na[1]))
        .collect();
    let cols: Vec<String> = DENOISE_RANGES
        .iter()
        .map(|r| format!("N_d {}-{}", r[0], r[1]))
        .collect();
    let values: Vec<Vec<(f64, String)>> = sweep
        .grid
        .chunks(DENOISE_RANGES.len())
        .map(|r| {
            r.iter()
                .map(|c| {
                    let v = &c.verdict;
                    (
                        v.episode_speedup,
                        format!(
                            "{:.0}% {:.2}×{}",
                            100.0 * v.row.success.mean,
                            v.episode_speedup,
                            if v.met { "" } else { " ✗" }
                        ),
                    )
                })
                .collect()
        })
        .collect();
    report::plots::heat_table(
        path,
        "DDPM + HVTS: success and speedup per episode over the DDPM-50 twin (✗ not met)",
        &rows,
        &cols,
        &values,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_grid_is_the_papers_clamped_to_the_chunk_and_k_varies_at_the_config_ranges() {
        let c = plans(([8, 15], [20, 40], 5), 15, true);
        assert_eq!(c.len(), 9 + 4 + 3);
        assert_eq!(
            c[3],
            Plan {
                na: [8, 15],
                nd: [10, 20],
                k: 5,
                axis: Axis::Grid
            }
        );
        assert_eq!(
            c[8],
            Plan {
                na: [12, 15],
                nd: [20, 60],
                k: 5,
                axis: Axis::Grid
            }
        );
        assert_eq!(
            c[9..13].iter().map(|x| x.k).collect::<Vec<_>>(),
            STAGE_COUNTS
        );
        assert!(c[9..13]
            .iter()
            .all(|x| x.na == [8, 15] && x.nd == [20, 40] && x.axis == Axis::Stages));
        assert_eq!(c[14].label(), "DDIM + HVTS N_a 8-15 N_d 10-20 K 5");
        assert_eq!(plans(([8, 15], [20, 40], 5), 15, false).len(), 13);
    }

    #[test]
    fn the_variants_keep_the_twin_first_and_rename_stages_for_other_k() {
        let mut t: toml::Table = toml::from_str(
            r#"
            [policy]
            horizon = 16
            n_obs_steps = 2
            [scheduler]
            kind = "hvts"
            n_stages = 5
            ranges = { n_action_steps = [8, 15], n_denoise_steps = [20, 40] }
            oracle = { kind = "trajectory", stage_names = ["a", "b", "c", "d", "e"] }
            [eval]
            [[eval.variants]]
            label = "DDPM-50"
            noise = { timestep_spacing = "trailing" }
            scheduler = { kind = "fixed", n_action_steps = 8, n_denoise_steps = 50 }
            [[eval.variants]]
            label = "DDIM + HVTS"
            noise = { kind = "ddim", timestep_spacing = "trailing" }
            [[eval.variants]]
            label = "DDIM-25"
            noise = { kind = "ddim", timestep_spacing = "trailing" }
            scheduler = { kind = "fixed", n_action_steps = 8, n_denoise_steps = 25 }
            "#,
        )
        .unwrap();
        let cells = sweep_variants(&mut t, Path::new("/o")).unwrap();
        let v = t["eval"]["variants"].as_array().unwrap();
        assert_eq!(cells.len(), 16);
        assert_eq!(
            v.len(),
            2 + 15,
            "K = 5 at the config's ranges is a grid cell, run once"
        );
        assert_eq!(v[0]["label"].as_str(), Some("DDPM-50"));
        assert_eq!(
            v[1]["label"].as_str(),
            Some("DDIM-25"),
            "the DDIM twin second"
        );
        let by = |l: &str| v.iter().find(|x| x["label"].as_str() == Some(l)).unwrap();
        let k2 = by("DDPM + HVTS N_a 8-15 N_d 20-40 K 2");
        assert_eq!(k2["noise"]["timestep_spacing"].as_str(), Some("trailing"));
        assert_eq!(
            k2["scheduler"]["table"].as_str(),
            Some("/o/tables/ddpm_na8-15_nd20-40_k2.toml")
        );
        assert_eq!(
            k2["scheduler"]["oracle"]["stage_names"]
                .as_array()
                .unwrap()
                .len(),
            2
        );
        let d = by("DDIM + HVTS N_a 8-15 N_d 5-10 K 5");
        assert_eq!(
            d["noise"]["kind"].as_str(),
            Some("ddim"),
            "the DDIM twin's noise table"
        );
        let k5 = by("DDPM + HVTS N_a 8-15 N_d 20-40 K 5");
        assert!(
            k5["scheduler"].get("oracle").is_none(),
            "K = 5 keeps the config's names"
        );
        // Without an hvts [scheduler] there is nothing to vary.
        let mut bare: toml::Table = toml::from_str("[eval]\n").unwrap();
        assert!(sweep_variants(&mut bare, Path::new("/o"))
            .unwrap_err()
            .to_string()
            .contains("must be `kind = \"hvts\"`"));
    }
}
