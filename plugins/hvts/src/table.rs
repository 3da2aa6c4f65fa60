//! The per-task schedule table: planned once by a stage oracle, written to a
//! human-editable TOML file, reused when present, checked on every load.
use std::path::Path;

use serde::Deserialize;
use vadf_api::{
    BudgetRanges, BuildContext, DemoTrace, Result, ScheduleTable, StageOracle, TaskContext,
    VadfError,
};

use crate::budgets;
use crate::error::HvtsError;
use crate::repair::Repairs;

const HEADER: &str = "# HVTS schedule table (written by `vadf hvts plan`; edit freely).
# One [[stages]] entry per stage in task order and one [[budgets]] entry per
# stage in the same order: n_action_steps = N_a (actions executed per chunk),
# n_denoise_steps = N_d (denoising steps per chunk), both inside [ranges].
# Exactly one stage must be the hardest (min N_a, max N_d).
# `format` is the file format; `signature` is the stage oracle's own data
# (the trajectory oracle's stage prototype); leave both as they are.
";

/// The table file format written and read: 2 since a stage's `signature` is
/// its oracle's opaque text (format 1, without a `format` key, held float lists).
pub const FORMAT: i64 = 2;

/// The top-level `format` key, read before the rest.
#[derive(Deserialize)]
struct Header {
    format: Option<i64>,
}

fn table_err(path: &Path, message: impl Into<String>) -> VadfError {
    HvtsError::Table {
        path: path.to_path_buf(),
        message: message.into(),
    }
    .into()
}

/// Reads and checks a table file.
pub fn load(path: &Path) -> Result<ScheduleTable> {
    let text = std::fs::read_to_string(path).map_err(|e| VadfError::io(path, e))?;
    let table = parse(&text).map_err(|m| table_err(path, m))?;
    budgets::check_ranges(&table.ranges).map_err(|m| table_err(path, m))?;
    let mut names = std::collections::HashSet::new();
    for s in &table.stages {
        if s.name.is_empty() || !names.insert(s.name.as_str()) {
            return Err(table_err(
                path,
                format!(
                    "stage name `{}` is empty or repeated; names must be unique",
                    s.name
                ),
            ));
        }
    }
    budgets::check(&table.stages, &table.budgets, &table.ranges).map_err(|m| table_err(path, m))?;
    Ok(table)
}

/// Parses a table file's text: its `format` first (an older or newer file
/// is refused with what to do), then the table (errors show the line).
fn parse(text: &str) -> std::result::Result<ScheduleTable, String> {
    let header: Header = toml::from_str(text).map_err(|e| e.to_string())?;
    match header.format {
        Some(FORMAT) => {}
        None => return Err(format!("has no `format` key: it was written by an older vadf (table format 1) and this one reads format {FORMAT}; re-plan with `vadf hvts plan CONFIG --force`")),
        Some(f) => return Err(format!("table format {f} is not the format {FORMAT} this vadf reads; re-plan with `vadf hvts plan CONFIG --force`")),
    }
    let mut root = toml::de::DeTable::parse(text).map_err(|e| e.to_string())?;
    root.get_mut().remove("format");
    ScheduleTable::deserialize(toml::de::Deserializer::from(root)).map_err(|mut e| {
        e.set_input(Some(text));
        e.to_string()
    })
}

/// Writes a table crash-safely (`vadf_api::atomic::write_atomic`: temp
/// file, fsync, rename) with an explanatory header.
pub fn save(table: &ScheduleTable, path: &Path) -> Result<()> {
    let body = toml::to_string_pretty(table).map_err(|e| table_err(path, e.to_string()))?;
    let text = format!("{HEADER}\nformat = {FORMAT}\n{body}");
    vadf_api::atomic::write_atomic(path, text.as_bytes())
}

/// Builds the table with `oracle` (decompose, then assign), or reuses the
/// file at `path` when it exists and `force` is false. A reused table must
/// have been made for the same task text and ranges.
pub async fn plan_async(
    oracle: &dyn StageOracle,
    task: &TaskContext,
    ranges: &BudgetRanges,
    path: &Path,
    force: bool,
) -> Result<ScheduleTable> {
    budgets::check_ranges(ranges).map_err(|m| VadfError::invalid("budget ranges", m))?;
    if path.exists() && !force {
        let t = load(path)?;
        if t.task != task.task {
            return Err(table_err(
                path,
                format!(
                    "was planned for task {:?}, not {:?}; re-plan with --force or point to another file",
                    t.task, task.task
                ),
            ));
        }
        if t.ranges != *ranges {
            return Err(table_err(
                path,
                format!(
                    "was planned with ranges {:?}, not {:?}; re-plan with --force",
                    t.ranges, ranges
                ),
            ));
        }
        if t.stages.len() != task.n_stages {
            tracing::warn!(target: "vadf::hvts", "{}: {} stages, config asks for {}; using the file as it is", path.display(), t.stages.len(), task.n_stages);
        }
        tracing::info!(target: "vadf::hvts", "reusing the schedule table {}", path.display());
        return Ok(t);
    }
    tracing::info!(target: "vadf::hvts", "planning {} stages with oracle {}", task.n_stages, oracle.describe());
    let stages = oracle.decompose(task).await?;
    if stages.is_empty() {
        return Err(VadfError::invalid(
            "stage decomposition",
            format!("oracle {} returned no stages", oracle.describe()),
        ));
    }
    let mut b = oracle.assign(task, &stages, ranges).await?;
    if let Err(problem) = budgets::check(&stages, &b, ranges) {
        if b.len() != stages.len() {
            return Err(VadfError::invalid(
                "budget assignment",
                format!("oracle {}: {problem}", oracle.describe()),
            ));
        }
        let mut rep = Repairs::default();
        rep.note(format!("oracle {}: {problem}", oracle.describe()));
        budgets::enforce(&stages, &mut b, ranges, &mut rep);
        rep.log("plan");
    }
    let table = ScheduleTable {
        task: task.task.clone(),
        oracle: oracle.describe(),
        ranges: *ranges,
        stages,
        budgets: b,
    };
    save(&table, path)?;
    tracing::info!(target: "vadf::hvts", "wrote the schedule table {}", path.display());
    Ok(table)
}

/// [`plan_async`] from synchronous code (runs it on a private runtime; safe
/// to call from inside another tokio runtime too).
pub fn plan(
    oracle: &dyn StageOracle,
    task: &TaskContext,
    ranges: &BudgetRanges,
    path: &Path,
    force: bool,
) -> Result<ScheduleTable> {
    let run = || -> Result<ScheduleTable> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| HvtsError::Runtime(e.to_string()))?;
        rt.block_on(plan_async(oracle, task, ranges, path, force))
    };
    if tokio::runtime::Handle::try_current().is_ok() {
        std::thread::scope(|s| {
            s.spawn(run).join().unwrap_or_else(|_| {
                Err(VadfError::invalid(
                    "hvts plan",
                    "the planning thread panicked",
                ))
            })
        })
    } else {
        run()
    }
}

/// What `vadf hvts plan CONFIG` does with the `[scheduler]` table of kind
/// `hvts`: builds its `[scheduler.oracle]`, resolves `table` against the
/// config file, and plans for `task` / `n_stages` / `ranges` of that table
/// with the given demos (the CLI loads them from the dataset or the sim's
/// expert). `ctx.key` should be the scheduler table's key (`scheduler`).
pub fn plan_for_config(
    ctx: &BuildContext,
    scheduler_table: &toml::Table,
    demos: Vec<DemoTrace>,
    force: bool,
) -> Result<ScheduleTable> {
    let p = crate::hvts_params::parse_hvts(ctx, scheduler_table)?;
    let oracle = ctx
        .registry
        .build_stage_oracle(&ctx.nested("oracle"), &p.oracle)?;
    let task = TaskContext {
        task: p.task.clone(),
        n_stages: p.n_stages,
        demos,
    };
    let ranges = crate::hvts_params::resolve_ranges(ctx, &p)?;
    plan(
        oracle.as_ref(),
        &task,
        &ranges,
        &ctx.resolve_path(&p.table),
        force,
    )
}

/// A human-readable view of a table (`vadf hvts show`).
pub fn show(table: &ScheduleTable) -> String {
    let r = &table.ranges;
    let mut s = format!(
        "HVTS schedule for task {:?}\noracle: {}; ranges: N_a {}..={}, N_d {}..={}\n\n",
        table.task,
        table.oracle,
        r.n_action_steps[0],
        r.n_action_steps[1],
        r.n_denoise_steps[0],
        r.n_denoise_steps[1]
    );
    let w = table
        .stages
        .iter()
        .map(|x| x.name.len())
        .max()
        .unwrap_or(5)
        .max(5);
    s.push_str(&format!(
        "{:>2}  {:<w$}  {:>4}  {:>4}  {:<7}  description\n",
        "#", "stage", "N_a", "N_d", ""
    ));
    for (i, (st, b)) in table.stages.iter().zip(&table.budgets).enumerate() {
        let hard = if budgets::is_hardest(b, r) {
            "hardest"
        } else {
            ""
        };
        s.push_str(&format!(
            "{:>2}  {:<w$}  {:>4}  {:>4}  {:<7}  {}\n",
            i + 1,
            st.name,
            b.n_action_steps,
            b.n_denoise_steps,
            hard,
            st.description
        ));
    }
    let n = table.budgets.len().max(1) as f64;
    s.push_str(&format!(
        "\nmean over stages: N_a {:.1}, N_d {:.1}\n",
        table
            .budgets
            .iter()
            .map(|b| b.n_action_steps as f64)
            .sum::<f64>()
            / n,
        table
            .budgets
            .iter()
            .map(|b| b.n_denoise_steps as f64)
            .sum::<f64>()
            / n
    ));
    s
}
