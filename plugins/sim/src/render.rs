//! A tiny anti-aliased rasteriser for top-down frames: discs, rings, boxes
//! and segments drawn by signed distance, workspace `[0, 1]²` with y up.
use vadf_api::RgbFrame;

use crate::geom::{Aabb, V2};

/// An RGB colour.
pub type Rgb = [u8; 3];

/// A frame being drawn.
pub struct Canvas {
    w: u32,
    h: u32,
    data: Vec<u8>,
}

impl Canvas {
    /// A `w`×`h` canvas filled with `bg`.
    pub fn new(w: u32, h: u32, bg: Rgb) -> Self {
        let mut data = Vec::with_capacity(w as usize * h as usize * 3);
        for _ in 0..(w as usize * h as usize) {
            data.extend_from_slice(&bg);
        }
        Canvas { w, h, data }
    }

    /// Pixels per workspace unit (the smaller side spans the workspace).
    fn scale(&self) -> f32 {
        self.w.min(self.h) as f32
    }

    /// Draws the shape whose signed distance (workspace units) is `sdf`,
    /// within the workspace-space bounding box `[lo, hi]`.
    fn shape(&mut self, lo: V2, hi: V2, colour: Rgb, alpha: f32, sdf: impl Fn(V2) -> f32) {
        let s = self.scale();
        let px = |v: f32| (v * s).floor() as i64;
        let x0 = px(lo.x).max(0);
        let x1 = (px(hi.x) + 1).min(self.w as i64 - 1);
        // y up in the workspace, rows down in the image.
        let y0 = (self.h as i64 - 1 - px(hi.y) - 1).max(0);
        let y1 = (self.h as i64 - px(lo.y)).min(self.h as i64 - 1);
        for row in y0..=y1 {
            for col in x0..=x1 {
                let p = V2::new(
                    (col as f32 + 0.5) / s,
                    (self.h as f32 - row as f32 - 0.5) / s,
                );
                // Coverage from the distance in pixels: one-pixel soft edge.
                let cov = (0.5 - sdf(p) * s).clamp(0.0, 1.0) * alpha;
                if cov <= 0.0 {
                    continue;
                }
                let i = (row as usize * self.w as usize + col as usize) * 3;
                for k in 0..3 {
                    let old = self.data[i + k] as f32;
                    self.data[i + k] = (old + (colour[k] as f32 - old) * cov).round() as u8;
                }
            }
        }
    }

    /// A filled disc.
    pub fn disc(&mut self, c: V2, r: f32, colour: Rgb, alpha: f32) {
        let m = V2::new(r + 0.02, r + 0.02);
        self.shape(c - m, c + m, colour, alpha, |p| p.dist(c) - r);
    }

    /// A ring of outer radius `r` and stroke `width`.
    pub fn ring(&mut self, c: V2, r: f32, width: f32, colour: Rgb) {
        let m = V2::new(r + 0.02, r + 0.02);
        self.shape(c - m, c + m, colour, 1.0, |p| {
            (p.dist(c) - (r - width / 2.0)).abs() - width / 2.0
        });
    }

    /// A filled box.
    pub fn rect(&mut self, b: Aabb, colour: Rgb) {
        let m = V2::new(0.02, 0.02);
        self.shape(
            b.centre - b.half - m,
            b.centre + b.half + m,
            colour,
            1.0,
            |p| b.sdf(p),
        );
    }

    /// A segment from `a` to `b` with round caps and half-width `r`.
    pub fn segment(&mut self, a: V2, b: V2, r: f32, colour: Rgb) {
        let lo = V2::new(a.x.min(b.x) - r - 0.02, a.y.min(b.y) - r - 0.02);
        let hi = V2::new(a.x.max(b.x) + r + 0.02, a.y.max(b.y) + r + 0.02);
        let ab = b - a;
        let len2 = ab.dot(ab).max(1e-12);
        self.shape(lo, hi, colour, 1.0, |p| {
            let t = ((p - a).dot(ab) / len2).clamp(0.0, 1.0);
            p.dist(a + ab * t) - r
        });
    }

    /// The finished frame.
    pub fn finish(self) -> RgbFrame {
        RgbFrame {
            width: self.w,
            height: self.h,
            data: self.data,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn px(f: &RgbFrame, x: u32, y: u32) -> [u8; 3] {
        let i = ((y * f.width + x) * 3) as usize;
        [f.data[i], f.data[i + 1], f.data[i + 2]]
    }

    #[test]
    fn disc_lands_where_expected_y_up() {
        let mut c = Canvas::new(100, 100, [255, 255, 255]);
        c.disc(V2::new(0.25, 0.75), 0.103, [255, 0, 0], 1.0);
        let f = c.finish();
        assert_eq!(f.data.len(), 100 * 100 * 3);
        // (0.25, 0.75) is column 25, row 25 (top-left quadrant).
        assert_eq!(px(&f, 25, 25), [255, 0, 0]);
        assert_eq!(px(&f, 75, 75), [255, 255, 255]);
        assert_eq!(px(&f, 25, 75), [255, 255, 255]);
        // Soft edge: a pixel on the rim is a blend.
        let edge = px(&f, 35, 25);
        assert!(edge[1] > 0 && edge[1] < 255, "{edge:?}");
    }
}
