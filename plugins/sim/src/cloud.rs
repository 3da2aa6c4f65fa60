//! Point clouds of a scene, as a top-down depth camera sees it after DP3's
//! workspace crop (the table removed): points on the top face of every
//! solid, `z` its height. Sampling is deterministic in the state (a Halton
//! sequence spread over the solids by area), so the same state always gives
//! the same cloud and an episode replays exactly.
use vadf_api::PointCloud;

use crate::geom::{Aabb, V2};

/// The top face of one solid.
#[derive(Debug, Clone, Copy)]
pub enum Face {
    /// A disc of centre and radius.
    Disc(V2, f32),
    /// An axis-aligned box.
    Box(Aabb),
}

impl Face {
    fn area(&self) -> f32 {
        match self {
            Face::Disc(_, r) => std::f32::consts::PI * r * r,
            Face::Box(b) => 4.0 * b.half.x * b.half.y,
        }
    }

    /// The point at `(u, v)` in `[0, 1)²`, area-uniform.
    fn at(&self, u: f32, v: f32) -> V2 {
        match *self {
            Face::Disc(c, r) => {
                let (s, t) = (r * u.sqrt(), std::f32::consts::TAU * v);
                V2::new(c.x + s * t.cos(), c.y + s * t.sin())
            }
            Face::Box(b) => V2::new(
                b.centre.x + (2.0 * u - 1.0) * b.half.x,
                b.centre.y + (2.0 * v - 1.0) * b.half.y,
            ),
        }
    }
}

/// A solid: its top face at height `z`.
#[derive(Debug, Clone, Copy)]
pub struct Solid {
    /// The top face.
    pub face: Face,
    /// Its height above the table.
    pub z: f32,
}

/// The `i`-th element of the van der Corput sequence in `base`.
fn radical_inverse(mut i: u32, base: u32) -> f32 {
    let (mut inv, mut f) = (0.0f64, 1.0f64 / base as f64);
    while i > 0 {
        inv += (i % base) as f64 * f;
        i /= base;
        f /= base as f64;
    }
    inv as f32
}

/// `n` points over `solids`, each getting a share of `n` proportional to its
/// area (largest remainder, every solid at least one point when `n` allows),
/// placed at Halton (2, 3) positions on its face.
pub fn sample(solids: &[Solid], n: usize) -> PointCloud {
    let total: f32 = solids
        .iter()
        .map(|s| s.face.area())
        .sum::<f32>()
        .max(f32::MIN_POSITIVE);
    let exact: Vec<f32> = solids
        .iter()
        .map(|s| n as f32 * s.face.area() / total)
        .collect();
    let floor = |e: f32| e.floor() as usize;
    let mut counts: Vec<usize> = exact
        .iter()
        .map(|&e| {
            if n >= solids.len() {
                floor(e).max(1)
            } else {
                floor(e)
            }
        })
        .collect();
    // the minimum of one may overshoot: take from the largest
    while counts.iter().sum::<usize>() > n {
        let k = (0..counts.len()).max_by_key(|&k| counts[k]).unwrap_or(0);
        counts[k] -= 1;
    }
    let mut order: Vec<usize> = (0..solids.len()).collect();
    order.sort_by(|&a, &b| (exact[b] - exact[b].floor()).total_cmp(&(exact[a] - exact[a].floor())));
    for k in order.iter().cycle().take(n - counts.iter().sum::<usize>()) {
        counts[*k] += 1;
    }
    let mut points = Vec::with_capacity(n);
    for (s, &c) in solids.iter().zip(&counts) {
        for i in 1..=c as u32 {
            let p = s.face.at(radical_inverse(i, 2), radical_inverse(i, 3));
            points.push([p.x, p.y, s.z]);
        }
    }
    PointCloud { points }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_lie_on_the_faces_in_proportion_to_area_and_repeat() {
        let solids = [
            Solid {
                face: Face::Disc(V2::new(0.3, 0.3), 0.05),
                z: 0.03,
            },
            Solid {
                face: Face::Box(Aabb {
                    centre: V2::new(0.7, 0.5),
                    half: V2::new(0.1, 0.2),
                }),
                z: 0.06,
            },
        ];
        for n in [1, 2, 7, 512, 1024] {
            let c = sample(&solids, n);
            assert_eq!(c.points.len(), n);
            assert_eq!(c.points, sample(&solids, n).points, "deterministic");
        }
        let c = sample(&solids, 1024);
        let on_disc = c.points.iter().filter(|p| p[2] == 0.03).count();
        // areas 0.00785 : 0.08 -> 91 of 1024 on the disc
        assert!((85..=97).contains(&on_disc), "{on_disc}");
        for p in &c.points {
            if p[2] == 0.03 {
                assert!(V2::new(p[0], p[1]).dist(V2::new(0.3, 0.3)) <= 0.05 + 1e-6);
            } else {
                assert!((p[0] - 0.7).abs() <= 0.1 + 1e-6 && (p[1] - 0.5).abs() <= 0.2 + 1e-6);
            }
        }
        // every solid is seen even when small
        assert_eq!(
            sample(&solids, 2)
                .points
                .iter()
                .filter(|p| p[2] == 0.03)
                .count(),
            1
        );
    }
}
