//! `push`: a disc pusher pushes a puck into a goal circle (quasi-static
//! contact, no grasping), then backs away.
use rand::Rng as _;
use vadf_api::rng::{seeded, Rng};
use vadf_api::RgbFrame;

use crate::cloud::{Face, Solid};
use crate::geom::{track, V2};
use crate::render::Canvas;
use crate::world::{Expert, Task, CONTROL_DT, SUBSTEPS};

/// State size: pusher xy, puck xy, goal xy.
pub const STATE_DIM: usize = 6;
/// Action size: target xy of the pusher.
pub const ACTION_DIM: usize = 2;
/// Stage names, in task order (index = `StepOutcome::true_stage`).
pub const STAGES: [&str; 4] = ["approach", "push", "align", "retract"];

/// Tracking gain of the pusher (1/s).
pub const KP: f32 = 15.0;
/// Speed limit of the pusher (units/s).
pub const VMAX: f32 = 0.4;
/// Pusher radius.
pub const PUSHER_R: f32 = 0.03;
/// Puck radius.
pub const PUCK_R: f32 = 0.04;
/// Goal tolerance: puck centre within this of the goal centre.
pub const GOAL_TOL: f32 = 0.02;
/// Retract distance: pusher centre this far from the puck centre for success.
pub const RETRACT_DIST: f32 = 0.12;
/// Puck-to-goal distance below which the task is in the align stage.
const ALIGN_STAGE_R: f32 = 0.06;
const R_SUM: f32 = PUSHER_R + PUCK_R;

/// The push world.
pub struct Push {
    tol: f32,
    pusher: V2,
    puck: V2,
    goal: V2,
    d0: f32,
}

impl Push {
    /// A world whose goal tolerance is [`GOAL_TOL`] times `tolerance_scale`.
    pub fn new(tolerance_scale: f32) -> Self {
        Push {
            tol: GOAL_TOL * tolerance_scale,
            pusher: V2::default(),
            puck: V2::default(),
            goal: V2::default(),
            d0: 1.0,
        }
    }

    fn in_goal(&self) -> bool {
        self.puck.dist(self.goal) <= self.tol
    }
}

impl Task for Push {
    fn reset(&mut self, seed: u64) {
        let mut rng = seeded(seed);
        self.goal = V2::new(rng.random_range(0.3..0.7), rng.random_range(0.3..0.7));
        loop {
            self.puck = V2::new(rng.random_range(0.15..0.85), rng.random_range(0.15..0.85));
            if self.puck.dist(self.goal) >= 0.25 {
                break;
            }
        }
        loop {
            self.pusher = V2::new(rng.random_range(0.08..0.92), rng.random_range(0.08..0.92));
            if self.pusher.dist(self.puck) >= 0.15 {
                break;
            }
        }
        self.d0 = self.puck.dist(self.goal);
    }

    fn state(&self) -> Vec<f32> {
        vec![
            self.pusher.x,
            self.pusher.y,
            self.puck.x,
            self.puck.y,
            self.goal.x,
            self.goal.y,
        ]
    }

    fn step(&mut self, action: &[f32]) {
        let target = V2::new(action[0], action[1]);
        let dt = CONTROL_DT / SUBSTEPS as f32;
        for _ in 0..SUBSTEPS {
            self.pusher =
                track(self.pusher, target, KP, VMAX, dt).clamp_box(PUSHER_R, 1.0 - PUSHER_R);
            let d = self.puck - self.pusher;
            if d.norm() < R_SUM {
                // Quasi-static contact: the puck is pushed out along the normal.
                let n = if d.norm() > 1e-9 {
                    d.unit()
                } else {
                    V2::new(1.0, 0.0)
                };
                self.puck = (self.pusher + n * R_SUM).clamp_box(PUCK_R, 1.0 - PUCK_R);
                let back = self.pusher - self.puck;
                if back.norm() < R_SUM {
                    // The puck is against the edge: the pusher is stopped.
                    self.pusher = self.puck + back.unit() * R_SUM;
                }
            }
        }
    }

    fn reward(&self) -> f32 {
        if self.success() {
            return 1.0;
        }
        let d = (self.puck.dist(self.goal) / self.d0.max(1e-3)).min(1.0);
        let mut r = 0.8 * (1.0 - d);
        if self.in_goal() {
            let away = (self.pusher.dist(self.puck) - R_SUM) / (RETRACT_DIST - R_SUM);
            r += 0.19 * away.clamp(0.0, 1.0);
        }
        r
    }

    fn success(&self) -> bool {
        self.in_goal() && self.pusher.dist(self.puck) >= RETRACT_DIST
    }

    fn stage(&self) -> usize {
        if self.in_goal() {
            return 3;
        }
        if self.puck.dist(self.goal) < ALIGN_STAGE_R {
            return 2;
        }
        let n = (self.goal - self.puck).unit();
        let rel = self.puck - self.pusher;
        if rel.norm() < R_SUM + 0.015 && rel.unit().dot(n) > 0.7 {
            1
        } else {
            0
        }
    }

    fn render(&self, w: u32, h: u32) -> RgbFrame {
        render_state(&self.state(), w, h)
    }
}

/// Draws a push state vector: goal (green ring of the tolerance), puck
/// (orange), pusher (blue).
pub fn render_state(s: &[f32], w: u32, h: u32) -> RgbFrame {
    let mut c = Canvas::new(w, h, [236, 236, 232]);
    let goal = V2::new(s[4], s[5]);
    c.disc(goal, PUCK_R + GOAL_TOL, [150, 215, 150], 1.0);
    c.ring(goal, PUCK_R + GOAL_TOL, 0.008, [40, 140, 40]);
    c.disc(V2::new(s[2], s[3]), PUCK_R, [235, 120, 30], 1.0);
    c.disc(V2::new(s[0], s[1]), PUSHER_R, [30, 60, 170], 1.0);
    c.finish()
}

/// The solids of a push state for its point cloud: goal pad, puck, pusher.
pub fn solids_state(s: &[f32]) -> Vec<Solid> {
    vec![
        Solid {
            face: Face::Disc(V2::new(s[4], s[5]), PUCK_R + GOAL_TOL),
            z: 0.005,
        },
        Solid {
            face: Face::Disc(V2::new(s[2], s[3]), PUCK_R),
            z: 0.03,
        },
        Solid {
            face: Face::Disc(V2::new(s[0], s[1]), PUSHER_R),
            z: 0.05,
        },
    ]
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Approach,
    Push,
    Retract(V2),
}

/// Scripted expert: circles around the puck to the side opposite the goal,
/// pushes along the puck-goal line with steering, slows down near the goal,
/// then backs away.
pub struct PushExpert {
    phase: Phase,
    fast: f32,
}

impl PushExpert {
    /// An expert for one episode; `rng` draws a speed factor.
    pub fn new(rng: &mut Rng) -> Self {
        let k: f32 = rng.random_range(0.85..1.15);
        PushExpert {
            phase: Phase::Approach,
            fast: 0.02 * k,
        }
    }
}

impl Expert for PushExpert {
    fn act(&mut self, s: &[f32]) -> Vec<f32> {
        let p = V2::new(s[0], s[1]);
        let puck = V2::new(s[2], s[3]);
        let goal = V2::new(s[4], s[5]);
        let d_goal = puck.dist(goal);
        let n = (goal - puck).unit();
        let behind = puck - n * (R_SUM + 0.02);
        let rel = p - puck;
        let rear = rel.unit().dot(n * -1.0);
        if let Phase::Push = self.phase {
            if d_goal < 0.005 {
                self.phase = Phase::Retract(n);
            } else if rear < 0.8 || rel.norm() > R_SUM + 0.04 {
                self.phase = Phase::Approach;
            }
        }
        if self.phase == Phase::Approach && (p.dist(behind) < 0.015 || d_goal < 0.005) {
            self.phase = if d_goal < 0.005 {
                Phase::Retract(n)
            } else {
                Phase::Push
            };
        }
        let target = match self.phase {
            Phase::Approach => {
                let side = if n.cross(rel) >= 0.0 { 1.0 } else { -1.0 };
                let r = R_SUM + 0.05;
                let way = if rear > 0.7 {
                    behind
                } else if rear > -0.3 {
                    puck + (n.perp() * side - n).unit() * r
                } else {
                    puck + n.perp() * (side * r)
                };
                p + (way - p).clamp_len(self.fast)
            }
            Phase::Push => {
                // Full speed far away, slowing down over the last stretch.
                let lead = if d_goal > ALIGN_STAGE_R {
                    0.6 * self.fast
                } else {
                    (d_goal * 0.3).clamp(0.002, 0.006)
                };
                puck - n * R_SUM + n * lead
            }
            Phase::Retract(dir) => {
                let away = puck - dir * (RETRACT_DIST + 0.04);
                p + (away - p).clamp_len(self.fast)
            }
        };
        vec![target.x.clamp(0.0, 1.0), target.y.clamp(0.0, 1.0)]
    }
}
