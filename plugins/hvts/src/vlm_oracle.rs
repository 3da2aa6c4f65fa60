//! The `vlm` stage oracle: the paper's three steps over any [`Vlm`]
//! (decomposition from keyframes, budget assignment, online top-k
//! classification), with reply sanitising, validation, a corrective retry
//! and the heuristic fallback. Every repair and fallback is logged.
use std::sync::{Arc, Mutex};

use serde::Deserialize;
use serde_json::Value;
use vadf_api::{
    async_trait, BudgetRanges, BuildContext, ContentPart, Decoding, Result, StageBelief,
    StageBudget, StageOracle, StageQuery, StageTemplate, TaskContext, TokenUsage, Vlm, VlmRequest,
};

use vadf_vlm_common::{add_usage, uniform_subset};

use crate::error::HvtsError;
use crate::repair::{self, normalise_name, preview, Repairs};
use crate::{budgets, prompts};

fn default_keyframes() -> usize {
    8
}
fn default_attempts() -> usize {
    2
}

/// Config of the `vlm` oracle (its `vlm` sub-table is the provider's).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlmOracleParams {
    /// Keyframes sampled uniformly from the demo for decomposition.
    #[serde(default = "default_keyframes")]
    pub n_keyframes: usize,
    /// VLM attempts per offline step before the heuristic fallback (a
    /// rejected reply is retried once with the problem stated).
    #[serde(default = "default_attempts")]
    pub max_attempts: usize,
    /// Decoding; defaults are the paper's (seed: the run seed).
    #[serde(default)]
    pub decoding: Option<Decoding>,
    /// The VLM provider table (`kind = "openai"`, ...).
    pub vlm: toml::Table,
}

pub(crate) fn validate(ctx: &BuildContext, table: &toml::Table) -> Result<()> {
    let p: VlmOracleParams = ctx.parse(table)?;
    check(ctx, &p)?;
    ctx.registry
        .validate(&ctx.nested("vlm"), vadf_api::PluginKind::Vlm, &p.vlm)
}

fn check(ctx: &BuildContext, p: &VlmOracleParams) -> Result<()> {
    ctx.check_range("n_keyframes", p.n_keyframes, 1, 64)?;
    ctx.check_range("max_attempts", p.max_attempts, 1, 10)?;
    if let Some(d) = &p.decoding {
        if !(0.0..=2.0).contains(&d.temperature) {
            return Err(ctx.config_error(
                "decoding.temperature",
                format!("{} is out of range; valid: 0 ..= 2", d.temperature),
            ));
        }
        if !(d.top_p > 0.0 && d.top_p <= 1.0) {
            return Err(ctx.config_error(
                "decoding.top_p",
                format!("{} is out of range; valid: > 0 ..= 1", d.top_p),
            ));
        }
        ctx.check_range("decoding.max_tokens", d.max_tokens, 1, 1 << 20)?;
    }
    Ok(())
}

pub(crate) fn build(ctx: &BuildContext, table: &toml::Table) -> Result<Box<dyn StageOracle>> {
    let p: VlmOracleParams = ctx.parse(table)?;
    check(ctx, &p)?;
    let vlm = ctx.registry.build_vlm(&ctx.nested("vlm"), &p.vlm)?;
    let decoding = p.decoding.unwrap_or(Decoding {
        seed: Some(ctx.seed),
        ..Decoding::default()
    });
    Ok(Box::new(VlmOracle::new(
        Arc::from(vlm),
        decoding,
        p.n_keyframes,
        p.max_attempts,
    )))
}

/// The `vlm` oracle.
pub struct VlmOracle {
    vlm: Arc<dyn Vlm>,
    decoding: Decoding,
    n_keyframes: usize,
    max_attempts: usize,
    usage: Mutex<TokenUsage>,
}

impl VlmOracle {
    /// An oracle over `vlm`.
    pub fn new(
        vlm: Arc<dyn Vlm>,
        decoding: Decoding,
        n_keyframes: usize,
        max_attempts: usize,
    ) -> Self {
        VlmOracle {
            vlm,
            decoding,
            n_keyframes: n_keyframes.max(1),
            max_attempts: max_attempts.max(1),
            usage: Mutex::new(TokenUsage::default()),
        }
    }

    /// Tokens used by this oracle's calls so far.
    pub fn usage(&self) -> TokenUsage {
        *self.usage.lock().unwrap_or_else(|p| p.into_inner())
    }

    async fn ask(&self, step: &str, parts: Vec<ContentPart>) -> Result<String> {
        let req = VlmRequest {
            system: Some(prompts::SYSTEM.to_string()),
            parts,
            decoding: self.decoding,
        };
        let reply = self.vlm.chat(&req).await?;
        if let Some(u) = reply.usage {
            add_usage(&mut self.usage.lock().unwrap_or_else(|p| p.into_inner()), u);
        }
        tracing::debug!(target: "vadf::hvts", "{step}: {} replied {}", self.vlm.describe(), preview(&reply.text));
        Ok(reply.text)
    }

    /// Runs an offline step up to `max_attempts` times; `parse` turns a reply
    /// into a value or says what is wrong (stated in the next attempt).
    async fn offline<T>(
        &self,
        step: &str,
        images: &[ContentPart],
        prompt: &str,
        parse: impl Fn(&str, &mut Repairs) -> std::result::Result<T, String>,
    ) -> Option<T> {
        let mut problem: Option<String> = None;
        for attempt in 1..=self.max_attempts {
            let mut parts = images.to_vec();
            let mut text = prompt.to_string();
            if let Some(p) = &problem {
                text.push_str(&prompts::fill(
                    prompts::CORRECTION,
                    &[("problem", p.clone())],
                ));
            }
            parts.push(ContentPart::Text(text));
            match self.ask(step, parts).await {
                Ok(reply) => {
                    let mut rep = Repairs::default();
                    match parse(&reply, &mut rep) {
                        Ok(v) => {
                            rep.log(step);
                            return Some(v);
                        }
                        Err(e) => {
                            rep.log(step);
                            tracing::warn!(target: "vadf::hvts", "{step}: reply rejected (attempt {attempt}/{}): {e}", self.max_attempts);
                            problem = Some(e);
                        }
                    }
                }
                Err(e) => {
                    tracing::warn!(target: "vadf::hvts", "{step}: VLM call failed (attempt {attempt}/{}): {e}", self.max_attempts);
                    problem = None;
                }
            }
        }
        None
    }
}

/// Generic stages used when the VLM gives no usable decomposition.
pub fn fallback_stages(task: &str, k: usize) -> Vec<StageTemplate> {
    let named: &[(&str, &str)] = match k {
        5 => &[
            ("approach", "free motion towards the object of the task"),
            (
                "grasp_or_contact",
                "precise contact with the object: grasping or engaging it",
            ),
            ("transport", "moving the object while holding or pushing it"),
            (
                "place_or_align",
                "precise placing or alignment of the object at the goal",
            ),
            (
                "release_and_retract",
                "releasing the object and moving away",
            ),
        ],
        3 => &[
            ("approach", "free motion towards the object of the task"),
            (
                "manipulate",
                "precise contact and manipulation of the object",
            ),
            ("finish", "completing the task and moving away"),
        ],
        _ => &[],
    };
    if !named.is_empty() {
        return named
            .iter()
            .map(|(n, d)| StageTemplate {
                name: n.to_string(),
                description: format!("{d} (task: {task})"),
                signature: None,
            })
            .collect();
    }
    (0..k)
        .map(|i| StageTemplate {
            name: format!("stage_{}", i + 1),
            description: format!(
                "part {} of {k} of the task, in time order (task: {task})",
                i + 1
            ),
            signature: None,
        })
        .collect()
}

fn parse_stages(
    reply: &str,
    k: usize,
    rep: &mut Repairs,
) -> std::result::Result<Vec<StageTemplate>, String> {
    let list = repair::parse_json_list(reply, rep)?;
    let mut out: Vec<StageTemplate> = Vec::new();
    for (i, item) in list.iter().enumerate() {
        let (raw_name, desc) = match item {
            Value::Object(m) => {
                let name = ["name", "stage_name", "stage"]
                    .iter()
                    .find_map(|k| m.get(*k).and_then(|v| v.as_str()).map(|s| (k, s)));
                let name = match name {
                    Some((k, s)) => {
                        if *k != "name" {
                            rep.note(format!("read the name of stage {} from key `{k}`", i + 1));
                        }
                        s.to_string()
                    }
                    None => return Err(format!("stage {} has no \"name\"", i + 1)),
                };
                let desc = m
                    .get("description")
                    .and_then(|v| v.as_str())
                    .unwrap_or("")
                    .to_string();
                (name, desc)
            }
            Value::String(s) => {
                rep.note(format!("stage {} was a bare string", i + 1));
                (s.clone(), String::new())
            }
            other => {
                return Err(format!(
                    "stage {} is not an object: {}",
                    i + 1,
                    preview(&other.to_string())
                ))
            }
        };
        let mut name = normalise_name(&raw_name);
        if name.is_empty() {
            name = format!("stage_{}", i + 1);
            rep.note(format!(
                "stage {} had an empty name; named it `{name}`",
                i + 1
            ));
        } else if name != raw_name {
            rep.note(format!("normalised stage name {raw_name:?} → `{name}`"));
        }
        if out.iter().any(|s| s.name == name) {
            let renamed = format!("{name}_{}", i + 1);
            rep.note(format!(
                "duplicate stage name `{name}`; renamed to `{renamed}`"
            ));
            name = renamed;
        }
        let description = if desc.trim().is_empty() {
            rep.note(format!("stage `{name}` had no description"));
            name.replace('_', " ")
        } else {
            desc.trim().to_string()
        };
        out.push(StageTemplate {
            name,
            description,
            signature: None,
        });
    }
    if out.len() != k {
        return Err(format!("expected exactly {k} stages, got {}", out.len()));
    }
    Ok(out)
}

/// One `(stage index, N_a, N_d)` per entry of the budget reply.
type Entry = (Option<usize>, Option<i64>, Option<i64>);

fn parse_budgets(
    reply: &str,
    stages: &[StageTemplate],
    ranges: &BudgetRanges,
    rep: &mut Repairs,
) -> std::result::Result<Vec<StageBudget>, String> {
    let list = repair::parse_json_list(reply, rep)?;
    let mut got: Vec<Entry> = list
        .iter()
        .enumerate()
        .map(|(i, item)| read_entry(i, item, stages, rep))
        .collect::<std::result::Result<_, _>>()?;
    // Unknown names but one entry per stage: match by position.
    if got.len() == stages.len() && got.iter().all(|g| g.0.is_none()) {
        rep.note("no entry named a known stage; matched entries to stages by position");
        for (i, g) in got.iter_mut().enumerate() {
            g.0 = Some(i);
        }
    }
    apply_entries(got, stages, ranges, rep)
}

/// Entry `i` of the budget reply: the stage it names (if known) and its
/// values, read leniently (other key names, numbers as strings).
fn read_entry(
    i: usize,
    item: &Value,
    stages: &[StageTemplate],
    rep: &mut Repairs,
) -> std::result::Result<Entry, String> {
    let Value::Object(m) = item else {
        return Err(format!(
            "entry {} is not an object: {}",
            i + 1,
            preview(&item.to_string())
        ));
    };
    let name = m.get("name").and_then(|v| v.as_str()).map(normalise_name);
    let idx = name
        .as_ref()
        .and_then(|n| stages.iter().position(|s| &s.name == n));
    if idx.is_none() {
        rep.note(format!(
            "entry {} names an unknown stage {:?}",
            i + 1,
            name.as_deref().unwrap_or("(none)")
        ));
    }
    let a = m
        .get("n_action_steps")
        .and_then(|v| repair::as_int(v, "n_action_steps", rep));
    let d_key = [
        "num_inference_steps",
        "n_denoise_steps",
        "num_denoising_steps",
        "n_inference_steps",
    ]
    .iter()
    .find(|k| m.contains_key(**k));
    let d = d_key.and_then(|k| {
        if *k != "num_inference_steps" {
            rep.note(format!("read num_inference_steps from key `{k}`"));
        }
        repair::as_int(&m[*k], "num_inference_steps", rep)
    });
    Ok((idx, a, d))
}

/// The budgets from the read entries: the heuristic's where a stage or value
/// is missing, then repaired with [`budgets::enforce`].
fn apply_entries(
    got: Vec<Entry>,
    stages: &[StageTemplate],
    ranges: &BudgetRanges,
    rep: &mut Repairs,
) -> std::result::Result<Vec<StageBudget>, String> {
    let fallback = budgets::heuristic(stages, ranges);
    let mut out = fallback.clone();
    let mut seen = vec![false; stages.len()];
    for (idx, a, d) in got {
        let Some(i) = idx else { continue };
        if seen[i] {
            rep.note(format!(
                "stage `{}` appeared twice; kept the first",
                stages[i].name
            ));
            continue;
        }
        seen[i] = true;
        match a {
            Some(a) => out[i].n_action_steps = a.max(0) as usize,
            None => rep.note(format!(
                "stage `{}` had no n_action_steps; used the heuristic",
                stages[i].name
            )),
        }
        match d {
            Some(d) => out[i].n_denoise_steps = d.max(0) as usize,
            None => rep.note(format!(
                "stage `{}` had no num_inference_steps; used the heuristic",
                stages[i].name
            )),
        }
    }
    let n_seen = seen.iter().filter(|s| **s).count();
    if n_seen == 0 {
        return Err(format!(
            "no entry matched the stages {}",
            stages
                .iter()
                .map(|s| s.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    for (i, s) in seen.iter().enumerate() {
        if !s {
            rep.note(format!(
                "stage `{}` was missing; used the heuristic budget",
                stages[i].name
            ));
        }
    }
    budgets::enforce(stages, &mut out, ranges, rep);
    Ok(out)
}

/// Parses `stage_name: probability` lines (also JSON objects or lists of
/// pairs; percentages; bullets and numbering) into a belief over known
/// stages, renormalised, best first, at most `top_k` entries.
pub fn parse_belief(
    reply: &str,
    stages: &[StageTemplate],
    top_k: usize,
    rep: &mut Repairs,
) -> std::result::Result<StageBelief, String> {
    let text = repair::strip_noise(reply, rep);
    let mut pairs: Vec<(String, f32)> = Vec::new();
    // JSON object {"name": p}?
    if let Ok(Value::Object(m)) = serde_json::from_str::<Value>(text.trim()) {
        rep.note("read probabilities from a JSON object");
        for (k, v) in m {
            if let Some(p) = v.as_f64() {
                pairs.push((k, p as f32));
            }
        }
    } else {
        pairs.extend(text.lines().filter_map(|line| belief_line(line, rep)));
    }
    let mut ranked: Vec<(String, f32)> = Vec::new();
    for (raw, p) in pairs {
        let n = normalise_name(&raw);
        match stages.iter().find(|s| s.name == n) {
            Some(s) => {
                if !(p.is_finite() && p >= 0.0) {
                    rep.note(format!("ignored invalid probability {p} for `{n}`"));
                } else if ranked.iter().any(|(x, _)| x == &s.name) {
                    rep.note(format!("stage `{n}` listed twice; kept the first"));
                } else {
                    ranked.push((s.name.clone(), p));
                }
            }
            None => rep.note(format!("ignored unknown stage {raw:?}")),
        }
    }
    if ranked.is_empty() {
        return Err(format!(
            "no `stage_name: probability` line names a known stage in {}",
            preview(reply)
        ));
    }
    ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
    ranked.truncate(top_k.max(1));
    let sum: f32 = ranked.iter().map(|r| r.1).sum();
    if sum <= 0.0 {
        let n = ranked.len() as f32;
        rep.note("probabilities summed to 0; made them uniform");
        for r in ranked.iter_mut() {
            r.1 = 1.0 / n;
        }
    } else {
        if (sum - 1.0).abs() > 0.05 {
            rep.note(format!("probabilities summed to {sum:.3}; renormalised"));
        }
        for r in ranked.iter_mut() {
            r.1 /= sum;
        }
    }
    Ok(StageBelief { ranked })
}

/// One `name: probability` line (bullets, numbering, `=`, percentages
/// accepted); other lines are noted and skipped.
fn belief_line(line: &str, rep: &mut Repairs) -> Option<(String, f32)> {
    let line = line.trim().trim_start_matches(['-', '*', '•', ' ']).trim();
    let line = line
        .trim_start_matches(|c: char| c.is_ascii_digit())
        .trim_start_matches(['.', ')'])
        .trim();
    let Some((name, p)) = line.rsplit_once(':').or_else(|| line.rsplit_once('=')) else {
        if !line.is_empty() {
            rep.note(format!("ignored line {}", preview(line)));
        }
        return None;
    };
    let p_raw = p.trim().trim_end_matches([',', ';', '.']).trim();
    let (num, pct) = match p_raw.strip_suffix('%') {
        Some(n) => (n.trim(), true),
        None => (p_raw, false),
    };
    let Ok(mut v) = num.parse::<f32>() else {
        rep.note(format!("ignored line {}", preview(line)));
        return None;
    };
    if pct {
        v /= 100.0;
        rep.note(format!("read a percentage in {}", preview(line)));
    }
    Some((
        name.trim().trim_matches(['`', '"', '\'', '*']).to_string(),
        v,
    ))
}

#[async_trait]
impl StageOracle for VlmOracle {
    fn describe(&self) -> String {
        format!("vlm/{}", self.vlm.describe())
    }

    async fn decompose(&self, task: &TaskContext) -> Result<Vec<StageTemplate>> {
        let k = task.n_stages;
        if k == 0 {
            return Err(HvtsError::Input("n_stages must be at least 1".into()).into());
        }
        let frames = task
            .demos
            .first()
            .map(|d| d.frames.as_slice())
            .unwrap_or(&[]);
        let idx = uniform_subset(frames.len(), self.n_keyframes);
        if frames.is_empty() {
            tracing::warn!(target: "vadf::hvts", "decompose: the demo has no frames; asking the VLM from the task text only");
        }
        let images: Vec<ContentPart> = idx
            .iter()
            .map(|&i| ContentPart::Image(frames[i].clone()))
            .collect();
        let prompt = prompts::fill(
            prompts::DECOMPOSE,
            &[
                ("n_frames", images.len().to_string()),
                ("task", task.task.clone()),
                ("k", k.to_string()),
            ],
        );
        let got = self
            .offline("decompose", &images, &prompt, |r, rep| {
                parse_stages(r, k, rep)
            })
            .await;
        Ok(match got {
            Some(s) => s,
            None => {
                let s = fallback_stages(&task.task, k);
                tracing::warn!(
                    target: "vadf::hvts",
                    "decompose: no usable VLM answer after {} attempts; using the heuristic fallback stages {}",
                    self.max_attempts,
                    s.iter().map(|s| s.name.as_str()).collect::<Vec<_>>().join(", ")
                );
                s
            }
        })
    }

    async fn assign(
        &self,
        task: &TaskContext,
        stages: &[StageTemplate],
        ranges: &BudgetRanges,
    ) -> Result<Vec<StageBudget>> {
        let prompt = prompts::fill(
            prompts::ASSIGN,
            &[
                ("task", task.task.clone()),
                ("stages", prompts::stage_list(stages)),
                ("a_min", ranges.n_action_steps[0].to_string()),
                ("a_max", ranges.n_action_steps[1].to_string()),
                ("d_min", ranges.n_denoise_steps[0].to_string()),
                ("d_max", ranges.n_denoise_steps[1].to_string()),
            ],
        );
        let got = self
            .offline("assign", &[], &prompt, |r, rep| {
                parse_budgets(r, stages, ranges, rep)
            })
            .await;
        Ok(match got {
            Some(b) => b,
            None => {
                tracing::warn!(
                    target: "vadf::hvts",
                    "assign: no usable VLM answer after {} attempts; using the heuristic fallback budgets",
                    self.max_attempts
                );
                budgets::heuristic(stages, ranges)
            }
        })
    }

    async fn classify(
        &self,
        stages: &[StageTemplate],
        query: &StageQuery,
        top_k: usize,
    ) -> Result<StageBelief> {
        if query.frames.is_empty() {
            return Err(HvtsError::Input(
                "the vlm oracle classifies from camera frames, but the query has none; use a robot that renders frames or the trajectory oracle".into(),
            )
            .into());
        }
        let current = match query.current_stage.and_then(|i| stages.get(i)) {
            Some(s) => prompts::fill(prompts::CURRENT_HINT, &[("name", s.name.clone())]),
            None => String::new(),
        };
        let mut parts: Vec<ContentPart> = query
            .frames
            .iter()
            .cloned()
            .map(ContentPart::Image)
            .collect();
        parts.push(ContentPart::Text(prompts::fill(
            prompts::CLASSIFY,
            &[
                ("n_frames", query.frames.len().to_string()),
                ("stages", prompts::stage_list(stages)),
                ("current", current),
                ("top_k", top_k.to_string()),
            ],
        )));
        let reply = self.ask("classify", parts).await?;
        let mut rep = Repairs::default();
        let belief = parse_belief(&reply, stages, top_k, &mut rep);
        rep.log("classify");
        belief.map_err(|e| HvtsError::Reply(format!("classify: {e}")).into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A VLM that reports absurd token counts.
    struct Greedy;

    #[async_trait]
    impl Vlm for Greedy {
        fn describe(&self) -> String {
            "greedy".into()
        }

        async fn chat(&self, _: &VlmRequest) -> Result<vadf_api::VlmReply> {
            Ok(vadf_api::VlmReply {
                text: "ok".into(),
                usage: Some(TokenUsage {
                    prompt_tokens: u64::MAX - 1,
                    completion_tokens: 3,
                }),
            })
        }
    }

    #[test]
    fn token_usage_sums_saturate() {
        let o = VlmOracle::new(Arc::new(Greedy), Decoding::default(), 8, 1);
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .unwrap();
        for _ in 0..2 {
            rt.block_on(o.ask("test", vec![ContentPart::Text("hi".into())]))
                .unwrap();
        }
        let u = o.usage();
        assert_eq!((u.prompt_tokens, u.completion_tokens), (u64::MAX, 6));
    }

    fn stages() -> Vec<StageTemplate> {
        ["reach", "grasp", "transport", "place", "retract"]
            .iter()
            .map(|n| StageTemplate {
                name: n.to_string(),
                description: format!("{n} it"),
                signature: None,
            })
            .collect()
    }

    #[test]
    fn belief_lines_with_noise() {
        let mut rep = Repairs::default();
        let b = parse_belief(
            "```\n1. grasp: 0.7\n- Reach: 20%\nplace: 0.1\nunknown_stage: 0.5\nI think so\n```",
            &stages(),
            3,
            &mut rep,
        )
        .unwrap();
        assert_eq!(b.ranked[0].0, "grasp");
        assert_eq!(b.ranked[1].0, "reach");
        assert_eq!(b.ranked.len(), 3);
        assert!((b.ranked.iter().map(|r| r.1).sum::<f32>() - 1.0).abs() < 1e-5);
        let all = rep.0.join("; ");
        assert!(
            all.contains("unknown stage")
                && all.contains("percentage")
                && all.contains("code fence"),
            "{all}"
        );
    }

    #[test]
    fn belief_from_json_and_errors() {
        let mut rep = Repairs::default();
        let b = parse_belief("{\"place\": 0.9, \"retract\": 0.1}", &stages(), 2, &mut rep).unwrap();
        assert_eq!(b.ranked[0].0, "place");
        assert!(parse_belief("no idea", &stages(), 2, &mut rep).is_err());
        assert!(parse_belief("fly: 0.9", &stages(), 2, &mut rep).is_err());
    }

    #[test]
    fn stages_count_and_names() {
        let mut rep = Repairs::default();
        let r = "[{\"name\": \"Reach Object\", \"description\": \"a\"}, {\"stage\": \"grasp\", \"description\": \"b\"}]";
        let s = parse_stages(r, 2, &mut rep).unwrap();
        assert_eq!(s[0].name, "reach_object");
        assert_eq!(s[1].name, "grasp");
        assert!(parse_stages(r, 3, &mut rep)
            .unwrap_err()
            .contains("exactly 3"));
    }

    #[test]
    fn budgets_unknown_names_and_missing() {
        let st = stages();
        let r = BudgetRanges::default();
        let mut rep = Repairs::default();
        let reply = "[{\"name\": \"reach\", \"n_action_steps\": 16, \"num_inference_steps\": 20},\
                     {\"name\": \"grasp\", \"n_action_steps\": \"8\", \"num_inference_steps\": 40},\
                     {\"name\": \"flying\", \"n_action_steps\": 10, \"num_inference_steps\": 30}]";
        let b = parse_budgets(reply, &st, &r, &mut rep).unwrap();
        budgets::check(&st, &b, &r).unwrap();
        assert_eq!((b[1].n_action_steps, b[1].n_denoise_steps), (8, 40));
        let all = rep.0.join("; ");
        assert!(
            all.contains("unknown stage \"flying\"") && all.contains("`transport` was missing"),
            "{all}"
        );
    }

    #[test]
    fn fallback_stages_have_k_entries() {
        for k in [1, 2, 3, 5, 7] {
            let s = fallback_stages("t", k);
            assert_eq!(s.len(), k);
        }
    }
}
