//! Budget rules shared by the oracles: spreading budgets from difficulty
//! scores with exactly one hardest stage, the paper's keyword heuristic
//! fallback, checks of budget ranges, and validation/repair of an assignment
//! (a VLM's or a hand-edited table's).
use vadf_api::{BudgetRanges, StageBudget, StageTemplate};

use crate::repair::Repairs;

/// Budgets from per-stage difficulty scores (higher = harder): the hardest
/// stage gets `(min N_a, max N_d)`; the others are spread by difficulty rank
/// over `N_d ∈ [min, max-1]` and `N_a ∈ [min+1, max]`, harder stages getting
/// more denoising steps and fewer executed actions.
pub fn spread(names: &[String], scores: &[f64], ranges: &BudgetRanges) -> Vec<StageBudget> {
    let k = names.len();
    let [a0, a1] = ranges.n_action_steps;
    let [d0, d1] = ranges.n_denoise_steps;
    if k == 0 {
        return Vec::new();
    }
    let hardest = argmax(scores);
    // Others by ascending difficulty (stable: ties keep task order).
    let mut others: Vec<usize> = (0..k).filter(|&i| i != hardest).collect();
    others.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    let mut out: Vec<StageBudget> = names
        .iter()
        .map(|n| StageBudget {
            name: n.clone(),
            n_action_steps: a0,
            n_denoise_steps: d1,
        })
        .collect();
    let d_top = d1.saturating_sub(1).max(d0);
    let a_bottom = (a0 + 1).min(a1);
    let m = others.len();
    for (rank, &i) in others.iter().enumerate() {
        let f = if m <= 1 {
            0.0
        } else {
            rank as f64 / (m - 1) as f64
        };
        out[i].n_denoise_steps = d0 + ((d_top - d0) as f64 * f).round() as usize;
        out[i].n_action_steps = a1 - ((a1 - a_bottom) as f64 * f).round() as usize;
    }
    out
}

fn argmax(v: &[f64]) -> usize {
    let mut best = 0;
    for (i, x) in v.iter().enumerate() {
        if *x > v[best] {
            best = i;
        }
    }
    best
}

const PRECISE: [&str; 25] = [
    "grasp",
    "pick",
    "insert",
    "align",
    "place",
    "put",
    "release",
    "contact",
    "push",
    "press",
    "rotate",
    "turn",
    "fine",
    "precise",
    "precision",
    "careful",
    "tight",
    "peg",
    "hole",
    "slot",
    "stack",
    "pour",
    "close",
    "open",
    "target",
];
const FREE: [&str; 12] = [
    "reach",
    "approach",
    "move",
    "transport",
    "carry",
    "lift",
    "retract",
    "return",
    "withdraw",
    "home",
    "travel",
    "away",
];

/// Keyword difficulty of a stage: precision words count +1, free-motion words −1.
pub fn keyword_score(stage: &StageTemplate) -> f64 {
    let text = format!("{} {}", stage.name, stage.description).to_lowercase();
    let words: Vec<&str> = text
        .split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .collect();
    let hit = |list: &[&str]| {
        words
            .iter()
            .filter(|w| list.iter().any(|k| w.starts_with(k)))
            .count() as f64
    };
    hit(&PRECISE) - hit(&FREE)
}

/// The heuristic fallback: budgets from [`keyword_score`]; ties broken
/// towards the middle of the task (where contact usually happens).
pub fn heuristic(stages: &[StageTemplate], ranges: &BudgetRanges) -> Vec<StageBudget> {
    let k = stages.len() as f64;
    let scores: Vec<f64> = stages
        .iter()
        .enumerate()
        .map(|(i, s)| keyword_score(s) - 1e-3 * (i as f64 - (k - 1.0) / 2.0).abs())
        .collect();
    let names: Vec<String> = stages.iter().map(|s| s.name.clone()).collect();
    spread(&names, &scores, ranges)
}

/// Whether `b` is the hardest budget of `ranges`.
pub fn is_hardest(b: &StageBudget, ranges: &BudgetRanges) -> bool {
    b.n_action_steps == ranges.n_action_steps[0] && b.n_denoise_steps == ranges.n_denoise_steps[1]
}

/// Checks that ranges are ordered and positive.
pub fn check_ranges(r: &BudgetRanges) -> std::result::Result<(), String> {
    let [a0, a1] = r.n_action_steps;
    let [d0, d1] = r.n_denoise_steps;
    if a0 == 0 || a0 > a1 {
        return Err(format!(
            "ranges.n_action_steps = [{a0}, {a1}]: need 1 <= min <= max"
        ));
    }
    if d0 == 0 || d0 > d1 {
        return Err(format!(
            "ranges.n_denoise_steps = [{d0}, {d1}]: need 1 <= min <= max"
        ));
    }
    Ok(())
}

/// Checks an assignment strictly (for tables read from disk): one budget per
/// stage in stage order, inside the ranges, exactly one hardest stage, not
/// all equal. Returns what is wrong.
pub fn check(
    stages: &[StageTemplate],
    budgets: &[StageBudget],
    ranges: &BudgetRanges,
) -> Result<(), String> {
    if stages.is_empty() {
        return Err("the table has no stages".into());
    }
    if budgets.len() != stages.len() {
        return Err(format!(
            "{} stages but {} budgets; give one budget per stage",
            stages.len(),
            budgets.len()
        ));
    }
    for (s, b) in stages.iter().zip(budgets) {
        if s.name != b.name {
            return Err(format!(
                "budget `{}` does not match stage `{}`; budgets must follow the stage order",
                b.name, s.name
            ));
        }
        if !ranges.contains(b.budget()) {
            return Err(format!(
                "stage `{}`: n_action_steps = {}, n_denoise_steps = {} lie outside the ranges {:?} / {:?}",
                b.name, b.n_action_steps, b.n_denoise_steps, ranges.n_action_steps, ranges.n_denoise_steps
            ));
        }
    }
    let hardest = budgets.iter().filter(|b| is_hardest(b, ranges)).count();
    if stages.len() > 1 {
        if hardest != 1 {
            return Err(format!(
                "{hardest} stages have the hardest budget (n_action_steps = {}, n_denoise_steps = {}); exactly one must",
                ranges.n_action_steps[0], ranges.n_denoise_steps[1]
            ));
        }
        if budgets.iter().all(|b| b.budget() == budgets[0].budget()) {
            return Err("all stages have the same budget; values must differ across stages".into());
        }
    }
    Ok(())
}

/// Repairs an assignment in place so that [`check`] passes: out-of-range
/// values are clamped, the hardest stage is made unique (the one with the
/// most denoising steps, then the fewest actions, then the highest keyword
/// score), and no other stage keeps the maximum N_d. All-equal assignments
/// are replaced by [`heuristic`]. Every change is recorded.
pub fn enforce(
    stages: &[StageTemplate],
    budgets: &mut [StageBudget],
    ranges: &BudgetRanges,
    repairs: &mut Repairs,
) {
    let a0 = ranges.n_action_steps[0];
    let [d0, d1] = ranges.n_denoise_steps;
    if budgets.len() > 1 && budgets.iter().all(|b| b.budget() == budgets[0].budget()) {
        repairs.note(format!(
            "all stages had the same budget (N_a = {}, N_d = {}); used the heuristic fallback",
            budgets[0].n_action_steps, budgets[0].n_denoise_steps
        ));
        budgets.clone_from_slice(&heuristic(stages, ranges));
        return;
    }
    clamp_into(budgets, ranges, repairs);
    if budgets.len() <= 1 {
        if let Some(b) = budgets.first_mut() {
            b.n_action_steps = a0;
            b.n_denoise_steps = d1;
        }
        return;
    }
    let chosen = choose_hardest(stages, budgets, ranges, repairs);
    budgets[chosen].n_action_steps = a0;
    budgets[chosen].n_denoise_steps = d1;
    let d_top = d1.saturating_sub(1).max(d0);
    for (i, b) in budgets.iter_mut().enumerate() {
        if i != chosen && b.n_denoise_steps >= d1 && d1 > d0 {
            repairs.note(format!(
                "stage `{}`: lowered N_d {} → {d_top} (only the hardest stage uses the maximum)",
                b.name, b.n_denoise_steps
            ));
            b.n_denoise_steps = d_top;
        }
    }
}

/// Clamps every budget into the ranges, noting each change.
fn clamp_into(budgets: &mut [StageBudget], ranges: &BudgetRanges, repairs: &mut Repairs) {
    let [a0, a1] = ranges.n_action_steps;
    let [d0, d1] = ranges.n_denoise_steps;
    for b in budgets.iter_mut() {
        let (a, d) = (
            b.n_action_steps.clamp(a0, a1),
            b.n_denoise_steps.clamp(d0, d1),
        );
        if (a, d) != (b.n_action_steps, b.n_denoise_steps) {
            repairs.note(format!(
                "stage `{}`: clamped N_a {} → {a}, N_d {} → {d} into the ranges",
                b.name, b.n_action_steps, b.n_denoise_steps
            ));
            b.n_action_steps = a;
            b.n_denoise_steps = d;
        }
    }
}

/// The one stage to keep (or make) hardest: the only hardest one, else the
/// one with the most denoising steps, then the fewest actions, then the
/// highest keyword score; the choice is noted.
fn choose_hardest(
    stages: &[StageTemplate],
    budgets: &[StageBudget],
    ranges: &BudgetRanges,
    repairs: &mut Repairs,
) -> usize {
    let (a0, d1) = (ranges.n_action_steps[0], ranges.n_denoise_steps[1]);
    let hard: Vec<usize> = (0..budgets.len())
        .filter(|&i| is_hardest(&budgets[i], ranges))
        .collect();
    if hard.len() == 1 {
        hard[0]
    } else {
        let pool: Vec<usize> = if hard.is_empty() {
            (0..budgets.len()).collect()
        } else {
            hard.clone()
        };
        let best = *pool
            .iter()
            .max_by(|&&x, &&y| {
                let kx = (
                    budgets[x].n_denoise_steps,
                    std::cmp::Reverse(budgets[x].n_action_steps),
                );
                let ky = (
                    budgets[y].n_denoise_steps,
                    std::cmp::Reverse(budgets[y].n_action_steps),
                );
                kx.cmp(&ky)
                    .then(keyword_score(&stages[x]).total_cmp(&keyword_score(&stages[y])))
                    .then(y.cmp(&x))
            })
            .expect("non-empty");
        if hard.is_empty() {
            repairs.note(format!(
                "no stage had the hardest budget; designated `{}` (most denoising steps) as hardest: N_a = {a0}, N_d = {d1}",
                budgets[best].name
            ));
        } else {
            repairs.note(format!(
                "{} stages had the hardest budget; kept `{}` as the only hardest",
                hard.len(),
                budgets[best].name
            ));
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn st(name: &str, desc: &str) -> StageTemplate {
        StageTemplate {
            name: name.into(),
            description: desc.into(),
            signature: None,
        }
    }

    fn pick_place() -> Vec<StageTemplate> {
        vec![
            st("reach_object", "move the gripper above the cube"),
            st(
                "grasp_object",
                "descend and close the gripper precisely on the cube",
            ),
            st("transport", "carry the cube past the obstacle"),
            st(
                "place_object",
                "lower the cube into the target zone and release it",
            ),
            st("retract", "move the gripper away"),
        ]
    }

    #[test]
    fn heuristic_has_one_hardest_and_passes_check() {
        let r = BudgetRanges::default();
        let s = pick_place();
        let b = heuristic(&s, &r);
        check(&s, &b, &r).unwrap();
        let hardest: Vec<&str> = b
            .iter()
            .filter(|x| is_hardest(x, &r))
            .map(|x| x.name.as_str())
            .collect();
        assert_eq!(hardest.len(), 1);
        assert!(hardest[0] == "grasp_object" || hardest[0] == "place_object");
        // Free motion gets the cheapest budget.
        let reach = &b[0];
        assert!(
            reach.n_denoise_steps < 30 && reach.n_action_steps > 12,
            "{reach:?}"
        );
    }

    #[test]
    fn spread_orders_by_difficulty() {
        let r = BudgetRanges::default();
        let names: Vec<String> = ["a", "b", "c", "d"].iter().map(|s| s.to_string()).collect();
        let b = spread(&names, &[0.0, 3.0, 1.0, 2.0], &r);
        assert_eq!((b[1].n_action_steps, b[1].n_denoise_steps), (8, 40));
        assert_eq!((b[0].n_action_steps, b[0].n_denoise_steps), (16, 20));
        assert!(b[3].n_denoise_steps > b[2].n_denoise_steps);
        assert!(b[3].n_action_steps < b[2].n_action_steps);
        assert_eq!(b[3].n_denoise_steps, 39);
    }

    #[test]
    fn enforce_makes_the_hardest_unique() {
        let r = BudgetRanges::default();
        let s = pick_place();
        let mut b: Vec<StageBudget> = s
            .iter()
            .zip([(16, 20), (8, 40), (12, 30), (8, 40), (16, 22)])
            .map(|(s, (a, d))| StageBudget {
                name: s.name.clone(),
                n_action_steps: a,
                n_denoise_steps: d,
            })
            .collect();
        let mut rep = Repairs::default();
        enforce(&s, &mut b, &r, &mut rep);
        check(&s, &b, &r).unwrap();
        assert!(
            rep.0.iter().any(|x| x.contains("2 stages had the hardest")),
            "{rep:?}"
        );
    }

    #[test]
    fn enforce_clamps_and_designates() {
        let r = BudgetRanges::default();
        let s = pick_place();
        let mut b: Vec<StageBudget> = s
            .iter()
            .zip([(20, 10), (9, 35), (12, 30), (10, 33), (16, 22)])
            .map(|(s, (a, d))| StageBudget {
                name: s.name.clone(),
                n_action_steps: a,
                n_denoise_steps: d,
            })
            .collect();
        let mut rep = Repairs::default();
        enforce(&s, &mut b, &r, &mut rep);
        check(&s, &b, &r).unwrap();
        assert_eq!((b[0].n_action_steps, b[0].n_denoise_steps), (16, 20));
        assert!(is_hardest(&b[1], &r));
        assert!(rep.0.iter().any(|x| x.contains("clamped")));
        assert!(rep
            .0
            .iter()
            .any(|x| x.contains("designated `grasp_object`")));
    }

    #[test]
    fn all_equal_goes_to_heuristic_and_check_rejects_it() {
        let r = BudgetRanges::default();
        let s = pick_place();
        let mut b: Vec<StageBudget> = s
            .iter()
            .map(|s| StageBudget {
                name: s.name.clone(),
                n_action_steps: 12,
                n_denoise_steps: 30,
            })
            .collect();
        assert!(check(&s, &b, &r)
            .unwrap_err()
            .contains("0 stages have the hardest"));
        let mut rep = Repairs::default();
        enforce(&s, &mut b, &r, &mut rep);
        assert_eq!(b, heuristic(&s, &r));
        assert!(rep.0[0].contains("same budget"));
    }

    #[test]
    fn check_names_order_and_ranges() {
        let r = BudgetRanges::default();
        let s = pick_place();
        let mut b = heuristic(&s, &r);
        b.swap(0, 1);
        assert!(check(&s, &b, &r).unwrap_err().contains("stage order"));
        let mut b = heuristic(&s, &r);
        b[0].n_denoise_steps = 99;
        assert!(check(&s, &b, &r)
            .unwrap_err()
            .contains("outside the ranges"));
        assert!(check(&s, &b[..2], &r)
            .unwrap_err()
            .contains("5 stages but 2"));
    }
}
