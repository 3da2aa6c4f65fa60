//! `pick-place`: reach an object, grasp it, carry it around a wall (left or
//! right), place it inside a zone and retract.
use rand::Rng as _;
use vadf_api::rng::{seeded, Rng};
use vadf_api::RgbFrame;

use crate::cloud::{Face, Solid};
use crate::geom::{track, Aabb, V2};
use crate::render::Canvas;
use crate::world::{Expert, Task, CONTROL_DT, SUBSTEPS};

/// State size: gripper xy, aperture, held, object xy, zone xy.
pub const STATE_DIM: usize = 8;
/// Action size: target xy, gripper command.
pub const ACTION_DIM: usize = 3;
/// Stage names, in task order (index = `StepOutcome::true_stage`).
pub const STAGES: [&str; 5] = ["reach", "grasp", "transport", "place", "retract"];

/// Tracking gain of the xy controller (1/s).
pub const KP: f32 = 15.0;
/// Speed limit of the gripper (units/s).
pub const VMAX: f32 = 0.4;
/// Aperture rate (full stroke per second): closing takes 0.2 s.
pub const APERTURE_RATE: f32 = 5.0;
/// Gripper body radius (collision with the wall and workspace edge).
pub const GRIPPER_R: f32 = 0.03;
/// Object radius.
pub const OBJECT_R: f32 = 0.025;
/// Zone radius (drawn).
pub const ZONE_R: f32 = 0.05;
/// Grasp tolerance: gripper centre within this of the object centre when the close completes.
pub const GRASP_TOL: f32 = 0.02;
/// Place tolerance: object centre within this of the zone centre when released.
pub const PLACE_TOL: f32 = 0.025;
/// Retract distance: open gripper this far from the placed object for success.
pub const RETRACT_DIST: f32 = 0.1;
/// The wall between the object's band and the zone's band.
pub const WALL: Aabb = Aabb {
    centre: V2::new(0.5, 0.5),
    half: V2::new(0.25, 0.06),
};
/// Gripper-to-object distance below which an unheld object is in the grasp stage.
const GRASP_STAGE_R: f32 = 0.05;
/// Object-to-zone distance below which a held object is in the place stage.
const PLACE_STAGE_R: f32 = 0.06;

/// Tolerances of one instance (the constants times `tolerance_scale`).
#[derive(Debug, Clone, Copy)]
pub struct Tolerances {
    /// See [`GRASP_TOL`].
    pub grasp: f32,
    /// See [`PLACE_TOL`].
    pub place: f32,
}

impl Tolerances {
    /// The defaults scaled by `k`.
    pub fn scaled(k: f32) -> Self {
        Tolerances {
            grasp: GRASP_TOL * k,
            place: PLACE_TOL * k,
        }
    }
}

/// The pick-place world.
pub struct PickPlace {
    tol: Tolerances,
    gripper: V2,
    aperture: f32,
    held: bool,
    offset: V2,
    object: V2,
    zone: V2,
    d0: f32,
}

impl PickPlace {
    /// A world with the given tolerances (call `reset` before use).
    pub fn new(tol: Tolerances) -> Self {
        PickPlace {
            tol,
            gripper: V2::default(),
            aperture: 0.0,
            held: false,
            offset: V2::default(),
            object: V2::default(),
            zone: V2::default(),
            d0: 1.0,
        }
    }

    fn placed(&self) -> bool {
        !self.held && self.object.dist(self.zone) <= self.tol.place
    }

    fn body_radius(&self) -> f32 {
        if self.held {
            GRIPPER_R.max(self.offset.norm() + OBJECT_R)
        } else {
            GRIPPER_R
        }
    }
}

impl Task for PickPlace {
    fn reset(&mut self, seed: u64) {
        let mut rng = seeded(seed);
        self.object = V2::new(rng.random_range(0.15..0.85), rng.random_range(0.12..0.30));
        self.zone = V2::new(rng.random_range(0.15..0.85), rng.random_range(0.72..0.84));
        loop {
            self.gripper = V2::new(rng.random_range(0.08..0.92), rng.random_range(0.05..0.35));
            if self.gripper.dist(self.object) > 0.12 {
                break;
            }
        }
        self.aperture = 0.0;
        self.held = false;
        self.offset = V2::default();
        self.d0 = self.object.dist(self.zone);
    }

    fn state(&self) -> Vec<f32> {
        vec![
            self.gripper.x,
            self.gripper.y,
            self.aperture,
            self.held as u8 as f32,
            self.object.x,
            self.object.y,
            self.zone.x,
            self.zone.y,
        ]
    }

    fn step(&mut self, action: &[f32]) {
        let target = V2::new(action[0], action[1]);
        let cmd = if action[2] > 0.5 { 1.0 } else { 0.0 };
        let dt = CONTROL_DT / SUBSTEPS as f32;
        for _ in 0..SUBSTEPS {
            let r = self.body_radius();
            let p = track(self.gripper, target, KP, VMAX, dt).clamp_box(r, 1.0 - r);
            self.gripper = WALL.push_out(p, r);
            let before = self.aperture;
            self.aperture += (cmd - self.aperture).clamp(-APERTURE_RATE * dt, APERTURE_RATE * dt);
            if self.held {
                self.object = self.gripper + self.offset;
                if self.aperture < 0.5 {
                    self.held = false;
                }
            } else if self.aperture >= 1.0 && before < 1.0 {
                // The close just completed: a grasp if the gripper is on the object.
                if self.gripper.dist(self.object) <= self.tol.grasp {
                    self.held = true;
                    self.offset = self.object - self.gripper;
                }
            }
        }
    }

    fn reward(&self) -> f32 {
        if self.success() {
            return 1.0;
        }
        if self.placed() {
            let g = (self.gripper.dist(self.object) / RETRACT_DIST).min(1.0);
            return 0.8 + 0.19 * g;
        }
        if self.held {
            let z = (self.object.dist(self.zone) / self.d0.max(1e-3)).min(1.0);
            return 0.3 + 0.45 * (1.0 - z);
        }
        0.25 * (1.0 - (self.gripper.dist(self.object) / 0.5).min(1.0))
    }

    fn success(&self) -> bool {
        self.placed() && self.aperture < 0.5 && self.gripper.dist(self.object) >= RETRACT_DIST
    }

    fn stage(&self) -> usize {
        if self.placed() {
            4
        } else if self.held {
            if self.object.dist(self.zone) < PLACE_STAGE_R {
                3
            } else {
                2
            }
        } else if self.gripper.dist(self.object) < GRASP_STAGE_R {
            1
        } else {
            0
        }
    }

    fn render(&self, w: u32, h: u32) -> RgbFrame {
        render_state(&self.state(), w, h)
    }
}

/// Draws a pick-place state vector: zone (green), wall (grey), object
/// (orange), gripper (blue; jaws apart when open, together and filled when closed).
pub fn render_state(s: &[f32], w: u32, h: u32) -> RgbFrame {
    let mut c = Canvas::new(w, h, [236, 236, 232]);
    let zone = V2::new(s[6], s[7]);
    c.disc(zone, ZONE_R, [120, 200, 120], 1.0);
    c.ring(zone, ZONE_R, 0.008, [40, 140, 40]);
    c.rect(WALL, [90, 90, 96]);
    let object = V2::new(s[4], s[5]);
    let g = V2::new(s[0], s[1]);
    let aperture = s[2].clamp(0.0, 1.0);
    if aperture >= 0.5 {
        c.disc(g, GRIPPER_R * 0.6, [30, 60, 170], 0.85);
    }
    // The object stays visible inside a closed gripper that holds it.
    c.disc(object, OBJECT_R, [235, 120, 30], 1.0);
    c.ring(g, GRIPPER_R, 0.006, [30, 60, 170]);
    // Jaws: two bars left and right of the centre, gap shrinking as it closes.
    let gap = GRIPPER_R * (1.0 - 0.7 * aperture);
    for side in [-1.0f32, 1.0] {
        let x = g.x + side * gap;
        c.segment(
            V2::new(x, g.y - 0.022),
            V2::new(x, g.y + 0.022),
            0.005,
            [20, 40, 130],
        );
    }
    c.finish()
}

/// The solids of a pick-place state for its point cloud: zone pad, wall,
/// object (lifted while held: state[3]) and the gripper's two jaws.
pub fn solids_state(s: &[f32]) -> Vec<Solid> {
    let (g, object) = (V2::new(s[0], s[1]), V2::new(s[4], s[5]));
    let aperture = s[2].clamp(0.0, 1.0);
    let gap = GRIPPER_R * (1.0 - 0.7 * aperture);
    let jaw = |side: f32| Solid {
        face: Face::Box(Aabb {
            centre: V2::new(g.x + side * gap, g.y),
            half: V2::new(0.005, 0.022),
        }),
        z: 0.08,
    };
    vec![
        Solid {
            face: Face::Disc(V2::new(s[6], s[7]), ZONE_R),
            z: 0.005,
        },
        Solid {
            face: Face::Box(WALL),
            z: 0.06,
        },
        Solid {
            face: Face::Disc(object, OBJECT_R),
            z: if s[3] > 0.5 { 0.05 } else { 0.03 },
        },
        jaw(-1.0),
        jaw(1.0),
    ]
}

/// Phases of the scripted pick-place expert.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Reach,
    /// Hovering on the grasp point before closing (steps so far).
    Settle(usize),
    Close,
    Reopen,
    Transport(usize),
    Place,
    /// Holding still over the zone before opening (steps so far).
    Dwell(usize),
    Release,
    Retract,
}

/// Steps the expert holds still before closing and before opening: timing
/// slack for a learned policy that executes its chunks open loop.
pub const DWELL_STEPS: usize = 3;

/// Scripted expert: approaches fast then slowly, closes on the object,
/// carries it along the route chosen at random per episode (left or right of
/// the wall), slows down over the zone, opens and retracts upward.
pub struct PickPlaceExpert {
    phase: Phase,
    side_x: f32,
    fast: f32,
    slow: f32,
    hold: V2,
    /// Pending deliberate miss: the first close is made this far off the object.
    fumble: Option<V2>,
}

impl PickPlaceExpert {
    /// An expert for one episode; `rng` draws the route and a speed factor.
    /// With probability `recovery` the episode demonstrates a recovery: the
    /// first close is made 0.03-0.045 off the object (a miss), then the
    /// gripper reopens, re-approaches and grasps properly.
    pub fn new(rng: &mut Rng, recovery: f32) -> Self {
        let left = rng.random_bool(0.5);
        let k: f32 = rng.random_range(0.85..1.15);
        // Drawn unconditionally so `recovery` never shifts the other draws.
        let u: f32 = rng.random();
        let angle: f32 = rng.random_range(0.0..std::f32::consts::TAU);
        let r: f32 = rng.random_range(0.03..0.045);
        PickPlaceExpert {
            phase: Phase::Reach,
            side_x: if left { 0.12 } else { 0.88 },
            fast: 0.02 * k,
            slow: 0.005 * k,
            hold: V2::default(),
            fumble: (u < recovery).then(|| V2::new(angle.cos(), angle.sin()) * r),
        }
    }

    /// Whether this episode's route goes left of the wall.
    pub fn goes_left(&self) -> bool {
        self.side_x < 0.5
    }
}

fn toward(pos: V2, goal: V2, lead: f32) -> V2 {
    pos + (goal - pos).clamp_len(lead)
}

impl Expert for PickPlaceExpert {
    fn demonstrates_recovery(&self) -> bool {
        self.fumble.is_some()
    }

    fn act(&mut self, s: &[f32]) -> Vec<f32> {
        let g = V2::new(s[0], s[1]);
        let aperture = s[2];
        let held = s[3] > 0.5;
        let obj = V2::new(s[4], s[5]);
        let zone = V2::new(s[6], s[7]);
        // Waypoints of the gripper; the last puts the object on the zone.
        let route = [
            V2::new(self.side_x, 0.32),
            V2::new(self.side_x, 0.68),
            g + (zone - obj),
        ];
        // Where to close: on the object, or off it for a deliberate miss.
        let grasp_at = obj + self.fumble.unwrap_or_default();
        // Phase transitions first, then the command of the current phase.
        loop {
            let next = match self.phase {
                Phase::Reach if g.dist(grasp_at) < 0.004 => Phase::Settle(0),
                Phase::Settle(k) if k >= DWELL_STEPS => Phase::Close,
                Phase::Close if held => Phase::Transport(0),
                Phase::Close if aperture >= 1.0 => {
                    self.fumble = None;
                    Phase::Reopen
                }
                Phase::Reopen if aperture <= 0.0 => Phase::Reach,
                Phase::Transport(i) if i < 2 && g.dist(route[i]) < 0.03 => Phase::Transport(i + 1),
                Phase::Transport(2) if obj.dist(zone) < 0.04 => Phase::Place,
                Phase::Place if obj.dist(zone) < 0.004 => {
                    self.hold = g;
                    Phase::Dwell(0)
                }
                Phase::Dwell(k) if k >= DWELL_STEPS => Phase::Release,
                Phase::Release if !held => Phase::Retract,
                // Dropped on the way (never by this expert, but be safe): start over.
                Phase::Transport(_) | Phase::Place | Phase::Dwell(_) if !held => Phase::Reach,
                p => p,
            };
            if next == self.phase {
                break;
            }
            self.phase = next;
        }
        let (target, grip) = match self.phase {
            Phase::Reach => {
                let lead = if g.dist(grasp_at) > 0.04 {
                    self.fast
                } else {
                    self.slow
                };
                (toward(g, grasp_at, lead), 0.0)
            }
            Phase::Settle(k) => {
                self.phase = Phase::Settle(k + 1);
                (grasp_at, 0.0)
            }
            Phase::Close => (grasp_at, 1.0),
            Phase::Reopen => (g, 0.0),
            Phase::Transport(i) => (toward(g, route[i], self.fast), 1.0),
            Phase::Place => (toward(g, g + (zone - obj), self.slow), 1.0),
            Phase::Dwell(k) => {
                self.phase = Phase::Dwell(k + 1);
                (self.hold, 1.0)
            }
            Phase::Release => (self.hold, 0.0),
            Phase::Retract => (toward(g, V2::new(zone.x, zone.y + 0.14), self.fast), 0.0),
        };
        vec![target.x.clamp(0.0, 1.0), target.y.clamp(0.0, 1.0), grip]
    }
}
