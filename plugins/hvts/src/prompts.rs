//! The prompts of the `vlm` oracle, in the paper's spirit: one system prompt
//! and one user prompt per step (decomposition, budget assignment, online
//! classification). `{placeholders}` are filled by [`fill`].

/// System prompt of every call.
pub const SYSTEM: &str = "You are an expert in robotic manipulation and in diffusion-policy \
control. You analyse images of a robot performing a task and answer strictly in the format \
requested, with no explanation.";

/// Step 1: decomposition from keyframes of one expert demonstration.
/// Placeholders: `{n_frames}`, `{task}`, `{k}`.
pub const DECOMPOSE: &str = "The {n_frames} images above are keyframes sampled uniformly in time \
from one expert demonstration of the task below, in chronological order (oldest first).

Task: {task}

Decompose the task into exactly {k} consecutive stages that together cover the whole \
demonstration, in the order in which they happen. Stages should differ in what the robot does \
and in how much precision it needs (free motion, approach, contact, grasping, alignment, \
placing, release...).

For each stage give:
- \"name\": a short identifier of lowercase words joined by underscores, e.g. \"grasp_object\";
- \"description\": one sentence on what the robot does in this stage and what it must be \
careful about, so that the stage can be recognised from a camera image.

Answer with a JSON list of exactly {k} objects and nothing else:
[{\"name\": \"stage_name\", \"description\": \"...\"}, ...]";

/// Step 2: budget assignment within ranges.
/// Placeholders: `{task}`, `{stages}`, `{a_min}`, `{a_max}`, `{d_min}`, `{d_max}`.
pub const ASSIGN: &str = "Task: {task}

The task consists of these stages, in order:
{stages}

A diffusion policy controls the robot. At each re-planning it generates a chunk of future actions \
with a number of denoising steps, then executes the first actions of the chunk. For every stage \
choose:
- \"n_action_steps\": how many actions are executed before re-planning, an integer in \
[{a_min}, {a_max}]. Fewer steps mean more frequent re-planning and faster correction.
- \"num_inference_steps\": how many denoising steps generate a chunk, an integer in \
[{d_min}, {d_max}]. More steps give more precise actions at a higher computational cost.

Stages that need precision (contact, grasping, alignment, insertion, placing) need more \
denoising steps and fewer executed actions; free motion needs fewer denoising steps and more \
executed actions. Designate exactly one stage as the hardest: give it n_action_steps = {a_min} \
and num_inference_steps = {d_max}; no other stage may use num_inference_steps = {d_max}. The \
values must differ across stages according to their difficulty.

Answer with a JSON list with one object per stage, in stage order, and nothing else:
[{\"name\": \"stage_name\", \"n_action_steps\": {a_max}, \"num_inference_steps\": {d_min}}, ...]";

/// Step 3: online classification from recent frames.
/// Placeholders: `{n_frames}`, `{stages}`, `{current}`, `{top_k}`.
pub const CLASSIFY: &str = "The {n_frames} images above are the most recent camera frames of a \
robot performing a task, in chronological order (oldest first, the last image is the current \
moment).

The task consists of these stages, in order:
{stages}
{current}
Which stage is the robot in at the last image? Stages progress in order and rarely go back. Give \
the {top_k} most likely stages with probabilities that sum to 1, most likely first, one per line \
in the format

stage_name: probability

and nothing else.";

/// Line added to [`CLASSIFY`] when the tracker already believes a stage. Placeholder: `{name}`.
pub const CURRENT_HINT: &str = "The robot was last believed to be in stage `{name}`.\n";

/// Appended to a prompt when the previous reply was rejected. Placeholder: `{problem}`.
pub const CORRECTION: &str = "\n\nYour previous answer was rejected: {problem}. Answer again, \
following the format exactly.";

/// Replaces every `{key}` in `template` with its value.
pub fn fill(template: &str, values: &[(&str, String)]) -> String {
    let mut s = template.to_string();
    for (k, v) in values {
        s = s.replace(&format!("{{{k}}}"), v);
    }
    s
}

/// The numbered `name: description` list the prompts embed.
pub fn stage_list(stages: &[vadf_api::StageTemplate]) -> String {
    stages
        .iter()
        .enumerate()
        .map(|(i, s)| format!("{}. {}: {}", i + 1, s.name, s.description))
        .collect::<Vec<_>>()
        .join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fill_replaces_every_placeholder() {
        let s = fill(
            DECOMPOSE,
            &[
                ("n_frames", "8".into()),
                ("task", "pick the cube".into()),
                ("k", "5".into()),
            ],
        );
        assert!(s.contains("exactly 5 consecutive") && s.contains("Task: pick the cube"));
        assert!(!s.contains("{k}") && !s.contains("{task}") && !s.contains("{n_frames}"));
        // JSON braces of the format example survive.
        assert!(s.contains("[{\"name\": \"stage_name\""));
    }
}
