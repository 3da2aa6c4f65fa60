//! The signature codec: a [`Prototype`] in a stage template's `signature`.
use super::layout::{Layout, Signal};
use super::prototype::Prototype;

impl Signal {
    fn code(&self) -> f32 {
        match self {
            Signal::Gripper => 1.0,
            Signal::Speed => 2.0,
            Signal::Velocity => 3.0,
            Signal::Curvature => 4.0,
            Signal::Dist { .. } => 5.0,
            Signal::State(_) => 6.0,
            Signal::SpeedOf(_) => 7.0,
        }
    }
}

impl Prototype {
    /// Encodes into a signature vector.
    pub fn to_signature(&self) -> Vec<f32> {
        let l = &self.layout;
        let mut s = vec![2.0, l.gripper_dim.map(|g| g as f32).unwrap_or(-1.0)];
        s.push(l.position_dims.len() as f32);
        s.extend(l.position_dims.iter().map(|&d| d as f32));
        s.push(l.signals.len() as f32);
        for sig in &l.signals {
            s.push(sig.code());
            match sig {
                Signal::Dist { a, b, floor } => {
                    s.push(a.len() as f32);
                    s.extend(a.iter().map(|&d| d as f32));
                    s.push(b.len() as f32);
                    s.extend(b.iter().map(|&d| d as f32));
                    s.push(*floor);
                }
                Signal::State(d) => s.push(*d as f32),
                Signal::SpeedOf(a) => {
                    s.push(a.len() as f32);
                    s.extend(a.iter().map(|&d| d as f32));
                }
                _ => {}
            }
        }
        s.push(l.smooth as f32);
        s.push(self.mean.len() as f32);
        s.extend(&self.weights);
        s.extend(&self.mean);
        s.extend(&self.std);
        s.extend([self.mean_speed, self.gripper_events, self.frac]);
        s
    }

    /// Decodes [`Prototype::to_signature`]'s output; errors say what is wrong.
    pub fn from_signature(sig: &[f32]) -> std::result::Result<Self, String> {
        let mut it = sig.iter().copied();
        let mut next = |what: &str| {
            it.next()
                .ok_or_else(|| format!("signature ends before {what}"))
        };
        let version = next("the version")?;
        if version != 1.0 && version != 2.0 {
            return Err(format!(
                "signature version {version} is not 1 or 2; re-plan the table with the trajectory oracle"
            ));
        }
        let index = |v: f32, what: &str| -> std::result::Result<usize, String> {
            if v >= 0.0 && v.fract() == 0.0 && v < 1e6 {
                Ok(v as usize)
            } else {
                Err(format!("{what} {v} is not a state index"))
            }
        };
        let g = next("gripper_dim")?;
        let gripper_dim = if g >= 0.0 {
            Some(index(g, "gripper_dim")?)
        } else {
            None
        };
        let n_pos = index(next("n_pos")?, "n_pos")?;
        let mut position_dims = Vec::new();
        for _ in 0..n_pos {
            position_dims.push(index(next("position dims")?, "position dim")?);
        }
        let n_sig = index(next("n_signals")?, "n_signals")?;
        let mut signals = Vec::new();
        for _ in 0..n_sig {
            let c = next("signals")?;
            let s = match c as i32 {
                1 => Signal::Gripper,
                2 => Signal::Speed,
                3 => Signal::Velocity,
                4 => Signal::Curvature,
                5 if version >= 2.0 => {
                    let mut point = |what: &str| -> std::result::Result<Vec<usize>, String> {
                        let n = index(next(what)?, what)?;
                        (0..n).map(|_| index(next(what)?, what)).collect()
                    };
                    let a = point("dist point a")?;
                    let b = point("dist point b")?;
                    if a.len() != b.len() || a.is_empty() {
                        return Err("dist points of different sizes".into());
                    }
                    let floor = next("dist floor")?;
                    Signal::Dist { a, b, floor }
                }
                6 if version >= 2.0 => Signal::State(index(next("state dim")?, "state dim")?),
                7 if version >= 2.0 => {
                    let n = index(next("speed point")?, "speed point")?;
                    let a = (0..n)
                        .map(|_| index(next("speed point")?, "speed point"))
                        .collect::<std::result::Result<Vec<_>, _>>()?;
                    if a.is_empty() {
                        return Err("a speed point without coordinates".into());
                    }
                    Signal::SpeedOf(a)
                }
                _ => return Err(format!("unknown signal code {c}")),
            };
            signals.push(s);
        }
        let smooth = index(next("smooth")?, "smooth")?;
        let n_cols = index(next("n_cols")?, "n_cols")?;
        let layout = Layout {
            gripper_dim,
            position_dims,
            signals,
            smooth: smooth.max(1),
        };
        if layout.n_cols() != n_cols {
            return Err(format!(
                "signature has {n_cols} columns but its layout gives {}",
                layout.n_cols()
            ));
        }
        let mut take = |n: usize, what: &str| -> std::result::Result<Vec<f32>, String> {
            (0..n).map(|_| next(what)).collect()
        };
        let weights = take(n_cols, "weights")?;
        let mean = take(n_cols, "means")?;
        let std = take(n_cols, "stds")?;
        let rest = take(3, "difficulty measures")?;
        if std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err("a standard deviation is not positive".into());
        }
        Ok(Prototype {
            layout,
            weights,
            mean,
            std,
            mean_speed: rest[0],
            gripper_events: rest[1],
            frac: rest[2],
        })
    }
}
