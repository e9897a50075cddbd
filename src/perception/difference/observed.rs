//! What the other stage observed at a point's place: version 2's rule (`shaders/project.wgsl`),
//! its native twin.

use super::{ProjectParams, SEEN_THROUGH};
use crate::ops::isa::Isa;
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
        let z = dot4(&self.to_cam[f * 3 + 2], c);
        if z <= 0.0 {
            return None;
        }
        let (u, v) = self.image(f, c, z);
        self.pixel(z, u, v)
    }

    /// Frame f's image coordinates of c at camera depth z.
    #[inline(always)]
    fn image(&self, f: usize, c: &[f32; 4], z: f32) -> (f32, f32) {
        let p = self.p;
        let u = p.fx * dot4(&self.to_cam[f * 3], c) / z + p.cx;
        let v = p.cy - p.fy * dot4(&self.to_cam[f * 3 + 1], c) / z;
        (u, v)
    }

    /// `project`'s answer from its figures: the pixel, if z is in front and (u, v) inside.
    #[inline(always)]
    fn pixel(&self, z: f32, u: f32, v: f32) -> Option<(f32, i32, i32)> {
        let p = self.p;
        if z <= 0.0 || u < 0.0 || v < 0.0 || u >= p.width as f32 || v >= p.height as f32 {
            return None;
        }
        Some((z, u as i32, v as i32))
    }

    /// What frame f shows around c's projection `at` (`project(f, c)`).
    fn look(&self, f: usize, at: Option<(f32, i32, i32)>, colour: [f32; 3]) -> Look {
        let p = self.p;
        let mut out = Look::default();
        let Some((z, iu, iv)) = at else {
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
        // through there, and the colour matches. `judge_at` then decides as the full window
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

    /// `look(f, project(f, c), _).through` without the rest of the window's figures: the centre pixel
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

    /// The point's gap if it changed (`SEEN_THROUGH`, or a colour change's depth gap), given
    /// its projection into frame `near` (`None` where there is no such frame or it is not
    /// seen there).
    fn judge_at(
        &self,
        x: &[f32; 4],
        colour: [f32; 3],
        near: u32,
        at: Option<(f32, i32, i32)>,
    ) -> Option<f32> {
        if x[3] == 0.0 {
            return None;
        }
        if near < self.p.frames {
            let l = self.look(near as usize, at, colour);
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
        let c = [x[0], x[1], x[2], 1.0];
        (0..self.p.frames as usize)
            .step_by(self.p.stride as usize)
            .any(|f| f as u32 != near && self.seen_through(f, &c))
            .then_some(SEEN_THROUGH)
    }

    /// `judge_at` of each of a frame's points (`points`, their packed colours `colours`, the
    /// first of them point `first` of its stage), all against frame `near`: (point, position,
    /// gap) of the changed ones, in order. Points are projected `LANES` at a time, in the
    /// widest vector unit this CPU has: the same operations a lane as `project`'s, so the
    /// answers are the same to the bit.
    pub(super) fn judge_frame(
        &self,
        points: &[[f32; 4]],
        colours: &[u32],
        near: u32,
        first: usize,
    ) -> Vec<(u32, [f32; 3], f32)> {
        #[cfg(target_arch = "x86_64")]
        {
            type Out = Vec<(u32, [f32; 3], f32)>;
            #[target_feature(enable = "avx512f")]
            fn avx512(v: &View, p: &[[f32; 4]], c: &[u32], near: u32, first: usize) -> Out {
                v.judge_frame_body(p, c, near, first)
            }
            #[target_feature(enable = "avx2,fma")]
            fn avx2(v: &View, p: &[[f32; 4]], c: &[u32], near: u32, first: usize) -> Out {
                v.judge_frame_body(p, c, near, first)
            }
            // SAFETY: each variant runs only where its features were detected.
            match Isa::detect() {
                Isa::Avx512 => return unsafe { avx512(self, points, colours, near, first) },
                Isa::Avx2 => return unsafe { avx2(self, points, colours, near, first) },
                Isa::Portable => {}
            }
        }
        self.judge_frame_body(points, colours, near, first)
    }

    #[inline(always)]
    fn judge_frame_body(
        &self,
        points: &[[f32; 4]],
        colours: &[u32],
        near: u32,
        first: usize,
    ) -> Vec<(u32, [f32; 3], f32)> {
        let mut out = Vec::new();
        let f = near as usize;
        let framed = near < self.p.frames;
        for (b, block) in points.chunks(LANES).enumerate() {
            let (mut z, mut u, mut v) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
            if framed && block.len() == LANES {
                for l in 0..LANES {
                    let x = &block[l];
                    let c = [x[0], x[1], x[2], 1.0];
                    z[l] = dot4(&self.to_cam[f * 3 + 2], &c);
                    (u[l], v[l]) = self.image(f, &c, z[l]);
                }
            }
            for (l, x) in block.iter().enumerate() {
                let at = match (framed, block.len() == LANES) {
                    (false, _) => None,
                    (true, true) => self.pixel(z[l], u[l], v[l]),
                    (true, false) => self.project(f, &[x[0], x[1], x[2], 1.0]),
                };
                let j = b * LANES + l;
                if let Some(g) = self.judge_at(x, unpack_rgb(colours[j]), near, at) {
                    out.push(((first + j) as u32, [x[0], x[1], x[2]], g));
                }
            }
        }
        out
    }
}

/// Points `View::judge_frame` projects side by side: a 256-bit register's f32 lanes (an
/// AVX-512 build uses the same blocks); a frame's last block, when shorter, goes one point at
/// a time.
const LANES: usize = 8;

#[cfg(test)]
mod tests {
    use super::super::ProjectParams;
    use super::{sqrt_at_most, View, LANES};
    use crate::perception::fuse::unpack_rgb;
    use crate::rng::Draw;

    /// A frame's points judged in blocks get `judge_at`'s answers point by point, with the
    /// projection taken one point at a time: counts that are not multiples of the block,
    /// points behind the camera, outside the image, unset (w = 0) and of no frame (`near`
    /// past the frames), depths invalid, near and far, colours near and far.
    #[test]
    fn a_frame_judged_in_blocks_answers_as_point_by_point() {
        let (frames, width, height) = (3usize, 13usize, 7usize);
        let mut draw = Draw::new(7, 0);
        let pixels = frames * width * height;
        let depth: Vec<f32> = (0..pixels)
            .map(|i| match i % 7 {
                0 => 0.0,
                1 => f32::NAN,
                _ => draw.range(0.5, 3.0) as f32,
            })
            .collect();
        let rgb: Vec<u32> = (0..pixels).map(|_| draw.index(1 << 24) as u32).collect();
        // Frame 0 is the camera at the origin; the others look along other axes from near it.
        let to_cam: Vec<[f32; 4]> = (0..frames)
            .flat_map(|f| {
                let t = [0.1 * f as f32, -0.2 * f as f32, 0.05 * f as f32];
                let rows = match f {
                    0 => [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                    1 => [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]],
                    _ => [[0.8, 0.0, -0.6], [0.0, 1.0, 0.0], [0.6, 0.0, 0.8]],
                };
                (0..3).map(move |k| {
                    let r: [f32; 3] = rows[k];
                    [r[0], r[1], r[2], t[k]]
                })
            })
            .collect();
        let p = ProjectParams {
            points: 0,
            first: 0,
            frames: frames as u32,
            capacity: 0,
            width: width as u32,
            height: height as u32,
            pixels_a: 0,
            stride: 1,
            fx: 6.5,
            fy: 6.0,
            cx: 6.5,
            cy: 3.5,
            margin: 0.05,
            margin_per_metre: 0.01,
            colour: 0.15,
            _pad1: 0.0,
        };
        let view = View {
            p: &p,
            depth: &depth,
            rgb: &rgb,
            to_cam: &to_cam,
            colour_squared: sqrt_at_most(p.colour),
        };
        let (mut changed, mut unchanged) = (0, 0);
        for n in [0, 1, LANES - 1, LANES, LANES + 3, 5 * LANES + 1, 200] {
            let points: Vec<[f32; 4]> = (0..n)
                .map(|i| {
                    let w = if i % 11 == 5 { 0.0 } else { 1.0 };
                    if i % 2 == 0 {
                        return [
                            draw.range(-3.0, 3.0) as f32,
                            draw.range(-2.0, 2.0) as f32,
                            draw.range(-1.0, 3.5) as f32,
                            w,
                        ];
                    }
                    // What frame 0 (the camera at the origin) saw at pixel i, give or take.
                    let px = (i * 5) % (width * height);
                    let d = depth[px] + draw.range(-0.03, 0.03) as f32;
                    let u = ((px % width) as f32 + 0.5 - p.cx) / p.fx;
                    let v = -((px / width) as f32 + 0.5 - p.cy) / p.fy;
                    [u * d, v * d, d, w]
                })
                .collect();
            // Every other colour is the one frame 0 saw there, so colour matches happen.
            let colours: Vec<u32> = (0..n)
                .map(|i| {
                    rgb[if i % 4 == 1 {
                        (i * 5) % (width * height)
                    } else {
                        i * 31 % pixels
                    }]
                })
                .collect();
            for near in [0u32, 2, frames as u32] {
                let blocks = view.judge_frame(&points, &colours, near, 100);
                let one_by_one: Vec<_> = points
                    .iter()
                    .zip(&colours)
                    .enumerate()
                    .filter_map(|(j, (x, &c))| {
                        let at = (near < p.frames)
                            .then(|| view.project(near as usize, &[x[0], x[1], x[2], 1.0]))
                            .flatten();
                        view.judge_at(x, unpack_rgb(c), near, at)
                            .map(|g| ((100 + j) as u32, [x[0], x[1], x[2]], g))
                    })
                    .collect();
                let bits = |v: &[(u32, [f32; 3], f32)]| -> Vec<(u32, u32)> {
                    v.iter().map(|r| (r.0, r.2.to_bits())).collect()
                };
                assert_eq!(bits(&blocks), bits(&one_by_one), "{n} points, near {near}");
                changed += blocks.len();
                unchanged += n - blocks.len();
            }
        }
        assert!(
            changed > 50 && unchanged > 50,
            "{changed} points changed, {unchanged} not: the test decides little"
        );
    }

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
