//! The simulator over stdin/stdout, one command per line, for scripts in
//! other languages (tools/learnability.py uses it). Commands:
//!
//! - `task NAME [MAX_STEPS]`: switch task (default pick-place, 300 steps)
//! - `demos N SEED [RECOVERY]`: `D LEN` then LEN lines `state.. | action..`, then `E ends..`
//! - `reset SEED`: `S state..`
//! - `step a0 a1 ..`: `R state.. | reward done success stage` (or `ERR message`)
use std::io::{BufRead, Write};

use vadf_sim::{generate_demos, DemoOptions, SimConfig, SimEnv, TaskKind};

fn join(v: &[f32]) -> String {
    v.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(" ")
}

fn main() {
    let mut cfg = SimConfig::new(TaskKind::PickPlace);
    let mut env = SimEnv::new(cfg.clone(), 0).expect("default config is valid");
    let stdin = std::io::stdin();
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    for line in stdin.lock().lines() {
        let Ok(line) = line else { break };
        let mut w = line.split_whitespace();
        let reply = match w.next() {
            Some("task") => {
                let r = w.next().unwrap_or("").parse::<TaskKind>().and_then(|t| {
                    cfg = SimConfig::new(t);
                    cfg.max_steps = w.next().and_then(|s| s.parse().ok());
                    env = SimEnv::new(cfg.clone(), 0)?;
                    Ok(())
                });
                match r {
                    Ok(()) => "OK".to_string(),
                    Err(e) => format!("ERR {e}"),
                }
            }
            Some("demos") => {
                let n = w.next().and_then(|s| s.parse().ok()).unwrap_or(1);
                let seed = w.next().and_then(|s| s.parse().ok()).unwrap_or(0);
                let recovery = w.next().and_then(|s| s.parse().ok()).unwrap_or(0.0);
                let opts = DemoOptions {
                    sim: cfg.clone(),
                    recovery,
                    ..DemoOptions::new(cfg.task, n, seed)
                };
                match generate_demos(&opts) {
                    Ok(d) => {
                        let b = &d.buffer;
                        let mut s = format!("D {}\n", b.len());
                        for t in 0..b.len() {
                            s += &format!("{} | {}\n", join(b.state_row(t)), join(b.action_row(t)));
                        }
                        let ends: Vec<String> =
                            b.episode_ends.iter().map(|e| e.to_string()).collect();
                        s + "E " + &ends.join(" ")
                    }
                    Err(e) => format!("ERR {e}"),
                }
            }
            Some("reset") => {
                let seed = w.next().and_then(|s| s.parse().ok()).unwrap_or(0);
                use vadf_api::RobotIo;
                match env.reset(seed) {
                    Ok(o) => format!("S {}", join(&o.state)),
                    Err(e) => format!("ERR {e}"),
                }
            }
            Some("step") => {
                let a: Vec<f32> = w.filter_map(|s| s.parse().ok()).collect();
                match env.step(&a) {
                    Ok(o) => format!(
                        "R {} | {} {} {} {}",
                        join(&o.observation.state),
                        o.reward,
                        o.done as u8,
                        o.success as u8,
                        o.true_stage.unwrap_or(0)
                    ),
                    Err(e) => format!("ERR {e}"),
                }
            }
            _ => format!("ERR unknown command `{line}`"),
        };
        if writeln!(out, "{reply}").and_then(|_| out.flush()).is_err() {
            break;
        }
    }
}
