//! `vadf demo`: the whole pipeline on the embedded simulator, no model server.
//!
//! 1. The sim's scripted expert writes pick-place demonstrations (in memory).
//! 2. A CPU-sized DP-C trains on them with ALN (learned timestep sampler +
//!    trajectory re-weighting).
//! 3. The VLM-free trajectory oracle plans the HVTS schedule tables.
//! 4. Fixed and HVTS schedules are evaluated with DDPM and DDIM on the same
//!    seeds; `report.md` / `report.json` hold the tables and plots.
use std::path::{Path, PathBuf};

use vadf_api::{Result, VadfError};
use vadf_runtime::trainer::TrainSummary;
use vadf_runtime::Composition;

use super::hvts::plan_all;
use super::train::train_and_plot;
use crate::report::{self, EvalReport};

/// The demo's config, as shipped in `examples/configs/demo.toml`.
pub const DEMO_CONFIG: &str = include_str!("../../examples/configs/demo.toml");

/// Arguments of `vadf demo`.
#[derive(clap::Args)]
pub struct Args {
    /// Output folder.
    #[arg(long, default_value = "runs/demo")]
    out: PathBuf,
    /// Evaluation episodes per variant (default: the demo config's 20).
    #[arg(long)]
    episodes: Option<usize>,
    /// Training steps (default: the demo config's).
    #[arg(long)]
    train_steps: Option<usize>,
    /// Also train with uniform samplers for the learning-curve comparison.
    #[arg(long)]
    compare_uniform: bool,
}

/// Runs `vadf demo` and prints where the report is.
pub fn run(a: Args) -> Result<()> {
    let dir = run_demo(&DemoOptions {
        out: a.out,
        episodes: a.episodes,
        train_steps: a.train_steps,
        compare_uniform: a.compare_uniform,
        plan_demos: 10,
    })?;
    println!("report: {}", dir.join("report.md").display());
    Ok(())
}

/// Options of `vadf demo`.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Output folder (default `runs/demo`).
    pub out: PathBuf,
    /// Evaluation episodes per variant (overrides the config).
    pub episodes: Option<usize>,
    /// Training steps (overrides the config).
    pub train_steps: Option<usize>,
    /// Also train with uniform samplers, for the learning-curve comparison.
    pub compare_uniform: bool,
    /// Demonstrations the trajectory oracle segments.
    pub plan_demos: usize,
}

/// Runs the demo; returns the folder holding `report.md`.
pub fn run_demo(opts: &DemoOptions) -> Result<PathBuf> {
    let out = &opts.out;
    std::fs::create_dir_all(out).map_err(|e| VadfError::io(out, e))?;
    let mut config: toml::Table = toml::from_str(DEMO_CONFIG)
        .map_err(|e| VadfError::invalid("demo config", e.to_string()))?;
    if let Some(n) = opts.episodes {
        table_mut(&mut config, "eval").insert("episodes".into(), toml::Value::Integer(n as i64));
    }
    if let Some(n) = opts.train_steps {
        table_mut(&mut config, "train").insert("steps".into(), toml::Value::Integer(n as i64));
    }
    let file = out.join("config.toml");
    let text =
        toml::to_string(&config).map_err(|e| VadfError::invalid("demo config", e.to_string()))?;
    crate::report::write_text(&file, &text)?;
    let comp = Composition::load(&file)?;
    comp.validate()?;

    eprintln!(
        "[1/4] training DP-C with ALN on {} expert demos",
        dataset_episodes(&comp)
    );
    let aln = train_and_plot(&comp, &out.join("train"), None)?;
    let uniform = if opts.compare_uniform {
        eprintln!("      ... and with uniform samplers, for comparison");
        let mut c = config.clone();
        let train = table_mut(&mut c, "train");
        train.remove("timestep_sampler");
        train.remove("episode_sampler");
        let f = out.join("config-uniform.toml");
        crate::report::write_text(
            &f,
            &toml::to_string(&c).map_err(|e| VadfError::invalid("demo config", e.to_string()))?,
        )?;
        Some(train_and_plot(
            &Composition::load(&f)?,
            &out.join("train-uniform"),
            None,
        )?)
    } else {
        None
    };
    let ckpt = aln
        .last_checkpoint
        .clone()
        .ok_or_else(|| VadfError::invalid("training", "finished without a checkpoint"))?;

    eprintln!("[2/4] planning HVTS schedules with the trajectory oracle");
    let plans = plan_all(&comp, opts.plan_demos, true)?;
    for (f, shown) in &plans {
        eprintln!("      {}\n{}", f.display(), indent(shown));
    }

    eprintln!("[3/4] evaluating fixed vs HVTS with DDPM and DDIM");
    let eval = report::evaluate_checkpoints(&comp, std::slice::from_ref(&ckpt), out)?;

    eprintln!("[4/4] writing the report");
    write_demo_report(out, &comp, &aln, uniform.as_ref(), &plans, &eval)?;
    Ok(out.clone())
}

fn dataset_episodes(comp: &Composition) -> i64 {
    comp.table("dataset")
        .and_then(|t| t.get("episodes"))
        .and_then(|e| e.as_integer())
        .unwrap_or(0)
}

fn table_mut<'a>(t: &'a mut toml::Table, key: &str) -> &'a mut toml::Table {
    t.entry(key.to_string())
        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        .as_table_mut()
        .expect("demo config sections are tables")
}

fn indent(s: &str) -> String {
    s.lines().map(|l| format!("      {l}\n")).collect()
}

fn rel(out: &Path, p: &Path) -> String {
    p.strip_prefix(out).unwrap_or(p).display().to_string()
}

/// Writes the demo's `report.md` and `report.json` from the same data.
fn write_demo_report(
    out: &Path,
    comp: &Composition,
    aln: &TrainSummary,
    uniform: Option<&TrainSummary>,
    plans: &[(PathBuf, String)],
    eval: &EvalReport,
) -> Result<()> {
    let train_dir = out.join("train");
    let plots: Vec<String> = [
        "loss.svg",
        "pi_heatmap.svg",
        "loss_per_timestep.svg",
        "trajectory_weights.svg",
    ]
    .iter()
    .map(|p| train_dir.join(p))
    .filter(|p| p.is_file())
    .map(|p| rel(out, &p))
    .collect();
    let mut md = format!(
        "# VADF demo: {}\n\nTask: {}\n\nConfig: `config.toml` (seed {}). Reproduce the evaluation with\n`vadf eval {} --checkpoint {}`.\n\n",
        comp.config.name,
        comp.config.task,
        comp.config.seed,
        out.join("config.toml").display(),
        aln.last_checkpoint.as_deref().map(|p| p.display().to_string()).unwrap_or_default(),
    );
    md.push_str("## Training (ALN)\n\n| run | steps | final loss | final val loss | ms / step |\n|---|---:|---:|---:|---:|\n");
    let row = |name: &str, s: &TrainSummary| {
        format!(
            "| {name} | {} | {:.5} | {} | {:.1} |\n",
            s.steps,
            s.final_loss,
            s.final_val_loss
                .map(|v| format!("{v:.5}"))
                .unwrap_or_else(|| "–".into()),
            s.mean_step_ms
        )
    };
    md.push_str(&row("ALN (aln + aln-reweight)", aln));
    if let Some(u) = uniform {
        md.push_str(&row("uniform", u));
    }
    md.push('\n');
    for p in &plots {
        md.push_str(&format!("![{p}]({p})\n"));
    }
    md.push_str("\n## HVTS schedules\n\n");
    for (f, shown) in plans {
        md.push_str(&format!("`{}`\n\n```text\n{}```\n\n", rel(out, f), shown));
    }
    md.push_str("## Evaluation\n\n");
    md.push_str(&eval.table_markdown);
    md.push('\n');
    for p in &eval.plots {
        md.push_str(&format!("![{p}]({p})\n"));
    }
    md.push_str(&report::videos_markdown(&eval.videos));
    crate::report::write_text(&out.join("report.md"), &md)?;
    let json = serde_json::json!({
        "name": comp.config.name,
        "seed": comp.config.seed,
        "training": { "aln": aln, "uniform": uniform },
        "schedules": plans.iter().map(|(f, s)| serde_json::json!({"file": rel(out, f), "table": s})).collect::<Vec<_>>(),
        "eval": { "rows": eval.rows, "plots": eval.plots, "videos": eval.videos },
        "plots": plots,
    });
    crate::report::write_json(&out.join("report.json"), &json)
}
