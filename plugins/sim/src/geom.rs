//! Small 2D geometry: vectors, disc/box contact.
use std::ops::{Add, Mul, Sub};

/// A 2D vector or point in workspace units (`[0, 1]²`, y up).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct V2 {
    /// x.
    pub x: f32,
    /// y.
    pub y: f32,
}

impl V2 {
    /// Builds a vector.
    pub const fn new(x: f32, y: f32) -> Self {
        V2 { x, y }
    }
    /// Euclidean length.
    pub fn norm(self) -> f32 {
        self.x.hypot(self.y)
    }
    /// Dot product.
    pub fn dot(self, o: V2) -> f32 {
        self.x * o.x + self.y * o.y
    }
    /// 2D cross product (z of the 3D one).
    pub fn cross(self, o: V2) -> f32 {
        self.x * o.y - self.y * o.x
    }
    /// Distance to `o`.
    pub fn dist(self, o: V2) -> f32 {
        (self - o).norm()
    }
    /// Unit vector, or zero for a (near) zero vector.
    pub fn unit(self) -> V2 {
        let n = self.norm();
        if n > 1e-9 {
            self * (1.0 / n)
        } else {
            V2::default()
        }
    }
    /// The vector rotated by +90°.
    pub fn perp(self) -> V2 {
        V2::new(-self.y, self.x)
    }
    /// The vector shortened to at most `max` length.
    pub fn clamp_len(self, max: f32) -> V2 {
        let n = self.norm();
        if n > max && n > 0.0 {
            self * (max / n)
        } else {
            self
        }
    }
    /// Component-wise clamp to `[lo, hi]`.
    pub fn clamp_box(self, lo: f32, hi: f32) -> V2 {
        V2::new(self.x.clamp(lo, hi), self.y.clamp(lo, hi))
    }
}

impl Add for V2 {
    type Output = V2;
    fn add(self, o: V2) -> V2 {
        V2::new(self.x + o.x, self.y + o.y)
    }
}

impl Sub for V2 {
    type Output = V2;
    fn sub(self, o: V2) -> V2 {
        V2::new(self.x - o.x, self.y - o.y)
    }
}

impl Mul<f32> for V2 {
    type Output = V2;
    fn mul(self, k: f32) -> V2 {
        V2::new(self.x * k, self.y * k)
    }
}

/// An axis-aligned box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Centre.
    pub centre: V2,
    /// Half extents.
    pub half: V2,
}

impl Aabb {
    /// Pushes a disc of radius `r` at `c` out of the box (sliding contact):
    /// returns the corrected centre.
    pub fn push_out(&self, c: V2, r: f32) -> V2 {
        let lo = self.centre - self.half;
        let hi = self.centre + self.half;
        let q = V2::new(c.x.clamp(lo.x, hi.x), c.y.clamp(lo.y, hi.y));
        let d = c - q;
        let n = d.norm();
        if n >= r {
            return c;
        }
        if n > 1e-9 {
            return q + d * (r / n);
        }
        // Centre inside the box: leave along the axis of least penetration.
        let pens = [
            (c.x - lo.x, V2::new(lo.x - r, c.y)),
            (hi.x - c.x, V2::new(hi.x + r, c.y)),
            (c.y - lo.y, V2::new(c.x, lo.y - r)),
            (hi.y - c.y, V2::new(c.x, hi.y + r)),
        ];
        pens.iter()
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|p| p.1)
            .unwrap_or(c)
    }

    /// Signed distance from `p` to the box surface (negative inside).
    pub fn sdf(&self, p: V2) -> f32 {
        let d = V2::new(
            (p.x - self.centre.x).abs() - self.half.x,
            (p.y - self.centre.y).abs() - self.half.y,
        );
        let outside = V2::new(d.x.max(0.0), d.y.max(0.0)).norm();
        outside + d.x.max(d.y).min(0.0)
    }
}

/// First-order tracking with a speed limit: moves `pos` toward `target` with
/// velocity `kp * (target - pos)` capped at `vmax`, for `dt` seconds.
pub fn track(pos: V2, target: V2, kp: f32, vmax: f32, dt: f32) -> V2 {
    let v = ((target - pos) * kp).clamp_len(vmax);
    pos + v * dt
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn push_out_slides_and_separates() {
        let b = Aabb {
            centre: V2::new(0.5, 0.5),
            half: V2::new(0.2, 0.05),
        };
        let c = b.push_out(V2::new(0.5, 0.57), 0.03);
        assert!((c.y - 0.58).abs() < 1e-6 && (c.x - 0.5).abs() < 1e-6);
        let free = V2::new(0.5, 0.7);
        assert_eq!(b.push_out(free, 0.03), free);
        let inside = b.push_out(V2::new(0.5, 0.54), 0.03);
        assert!(b.sdf(inside) >= 0.03 - 1e-6);
        assert!(b.sdf(V2::new(0.5, 0.5)) < 0.0);
    }

    #[test]
    fn track_is_speed_limited() {
        let p = track(V2::new(0.0, 0.0), V2::new(1.0, 0.0), 15.0, 0.4, 0.01);
        assert!((p.x - 0.004).abs() < 1e-7);
        let q = track(V2::new(0.0, 0.0), V2::new(0.01, 0.0), 15.0, 0.4, 0.01);
        assert!((q.x - 0.0015).abs() < 1e-7);
    }
}
