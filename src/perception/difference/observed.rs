//! What the other stage observed at a point's place: version 2's rule (`shaders/project.wgsl`),
//! its native twin.

use super::{ProjectParams, SEEN_THROUGH};
use crate::perception::fuse::{dot4, unpack_rgb, valid_depth};

/// What the other stage observed (version 2's native twin of `shaders/project.wgsl`).
pub(super) struct View<'a> {
    pub(super) p: &'a ProjectParams,
    pub(super) depth: &'a [f32],
    pub(super) rgb: &'a [u32],
    pub(super) to_cam: &'a [[f32; 4]],
    /// `sqrt_at_most(p.colour)`.
    pub(super) colour_squared: f32,
}

/// The largest f32 whose square root is at most `c`: as sqrt is correctly rounded and never
/// decreasing, `x.sqrt() <= c` exactly when `x <= sqrt_at_most(c)`, for every x >= 0.
pub(super) fn sqrt_at_most(c: f32) -> f32 {
    if c.is_nan() || c == f32::INFINITY {
        return c;
    }
    if c < 0.0 {
        return -1.0;
    }
    let mut t = c * c;
    while t.sqrt() > c {
        t = t.next_down();
    }
    while t.next_up().sqrt() <= c {
        t = t.next_up();
    }
    t
}

/// What one frame shows around a point's projection (`look` in the shader).
#[derive(Default)]
struct Look {
    through: bool,
    same: bool,
    band: u32,
    gap: f32,
}

impl View<'_> {
    /// Where frame f sees c: its camera depth z and pixel (u, v), if in front and inside.
    fn project(&self, f: usize, c: &[f32; 4]) -> Option<(f32, i32, i32)> {
        let p = self.p;
        let z = dot4(&self.to_cam[f * 3 + 2], c);
        if z <= 0.0 {
            return None;
        }
        let u = p.fx * dot4(&self.to_cam[f * 3], c) / z + p.cx;
        let v = p.cy - p.fy * dot4(&self.to_cam[f * 3 + 1], c) / z;
        if u < 0.0 || v < 0.0 || u >= p.width as f32 || v >= p.height as f32 {
            return None;
        }
        Some((z, u as i32, v as i32))
    }

    fn look(&self, f: usize, c: &[f32; 4], colour: [f32; 3]) -> Look {
        let p = self.p;
        let mut out = Look::default();
        let Some((z, iu, iv)) = self.project(f, c) else {
            return out;
        };
        let m = p.margin + p.margin_per_metre * z;
        let same_colour = |px: usize| {
            let b = unpack_rgb(self.rgb[px]);
            let (dr, dg, db) = (b[0] - colour[0], b[1] - colour[1], b[2] - colour[2]);
            // (...).sqrt() <= p.colour
            dr * dr + dg * dg + db * db <= self.colour_squared
        };
        // Most points are what the frame saw at their own pixel: the window cannot be seen
        // through there, and the colour matches. `judge` then decides as the full window
        // would (not seen through, same colour); band and gap are left unset, which it does
        // not read in that case.
        let centre = (f * p.height as usize + iv as usize) * p.width as usize + iu as usize;
        let d = self.depth[centre];
        if valid_depth(d) && (d - z).abs() <= m && same_colour(centre) {
            out.same = true;
            return out;
        }
        let mut through = true;
        for dv in -1..=1 {
            for du in -1..=1 {
                let pu = (iu + du).clamp(0, p.width as i32 - 1) as usize;
                let pv = (iv + dv).clamp(0, p.height as i32 - 1) as usize;
                let px = (f * p.height as usize + pv) * p.width as usize + pu;
                let d = self.depth[px];
                let valid = valid_depth(d);
                through = through && valid && d > z + m;
                if valid && (d - z).abs() <= m {
                    out.band += 1;
                    out.gap += d - z;
                    if same_colour(px) {
                        out.same = true;
                    }
                }
            }
        }
        out.through = through;
        out
    }

    /// `look(f, c, _).through` without the rest of the window's figures: the centre pixel
    /// first, which rejects most frames that see a point at all, and the first pixel that is
    /// not beyond the point ends the test.
    fn seen_through(&self, f: usize, c: &[f32; 4]) -> bool {
        let p = self.p;
        let Some((z, iu, iv)) = self.project(f, c) else {
            return false;
        };
        let beyond = z + (p.margin + p.margin_per_metre * z);
        let frame = f * p.height as usize;
        let at = |du: i32, dv: i32| {
            let pu = (iu + du).clamp(0, p.width as i32 - 1) as usize;
            let pv = (iv + dv).clamp(0, p.height as i32 - 1) as usize;
            let d = self.depth[(frame + pv) * p.width as usize + pu];
            valid_depth(d) && d > beyond
        };
        at(0, 0) && (-1..=1).all(|dv| (-1..=1).all(|du| (du == 0 && dv == 0) || at(du, dv)))
    }

    /// The point's gap if it changed (`SEEN_THROUGH`, or a colour change's depth gap).
    pub(super) fn judge(&self, x: &[f32; 4], colour: [f32; 3], near: u32) -> Option<f32> {
        if x[3] == 0.0 {
            return None;
        }
        let c = [x[0], x[1], x[2], 1.0];
        if near < self.p.frames {
            let l = self.look(near as usize, &c, colour);
            if l.through {
                return Some(SEEN_THROUGH);
            }
            if l.same {
                return None;
            }
            if l.band > 0 {
                return Some(l.gap / l.band as f32);
            }
        }
        (0..self.p.frames as usize)
            .step_by(self.p.stride as usize)
            .any(|f| f as u32 != near && self.seen_through(f, &c))
            .then_some(SEEN_THROUGH)
    }
}

#[cfg(test)]
mod tests {
    use super::sqrt_at_most;

    /// `x.sqrt() <= c` and `x <= sqrt_at_most(c)` agree on every x near c^2, for thresholds
    /// around differencing's colour tolerance and odd ones.
    #[test]
    fn the_squared_threshold_decides_as_the_square_root_does() {
        for c in [
            0.0f32,
            1e-30,
            0.05,
            0.1,
            0.12,
            0.15,
            0.2,
            0.3,
            1.0,
            1.7,
            1e18,
            f32::MAX,
        ] {
            let t = sqrt_at_most(c);
            let around = (c * c).min(f32::MAX).to_bits();
            for bits in around.saturating_sub(64)..=around.saturating_add(64).min(0x7f7f_ffff) {
                let x = f32::from_bits(bits);
                assert_eq!(x.sqrt() <= c, x <= t, "c {c}, x {x}");
            }
        }
        // No distance is within a negative or NaN tolerance.
        assert!(0.0 > sqrt_at_most(-1.0) && sqrt_at_most(f32::NAN).is_nan());
        assert!(f32::MAX <= sqrt_at_most(f32::INFINITY));
    }
}
