//! A small RGB raster for the pictures people look at (loss curves, rooms from above), saved as
//! PNG through a temporary file.

use crate::error::{Error, Result};
use std::path::Path;

pub type Rgb = [u8; 3];

pub struct Canvas {
    pub width: usize,
    pub height: usize,
    px: Vec<u8>,
}

impl Canvas {
    pub fn new(width: usize, height: usize, background: Rgb) -> Self {
        Self {
            width,
            height,
            px: background
                .iter()
                .copied()
                .cycle()
                .take(width * height * 3)
                .collect(),
        }
    }

    pub fn set(&mut self, x: i64, y: i64, rgb: Rgb) {
        if (0..self.width as i64).contains(&x) && (0..self.height as i64).contains(&y) {
            let i = (y as usize * self.width + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&rgb);
        }
    }

    /// Bresenham's line.
    pub fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), rgb: Rgb) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.set(x, y, rgb);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Fills a convex polygon (pixel centres inside every edge's half-plane).
    pub fn fill_convex(&mut self, poly: &[(f64, f64)], rgb: Rgb) {
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(x, y) in poly {
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        }
        let area: f64 = (0..poly.len())
            .map(|i| {
                let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
                a.0 * b.1 - b.0 * a.1
            })
            .sum();
        for py in y0.floor() as i64..=y1.ceil() as i64 {
            for px in x0.floor() as i64..=x1.ceil() as i64 {
                let (cx, cy) = (px as f64 + 0.5, py as f64 + 0.5);
                let inside = (0..poly.len()).all(|i| {
                    let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
                    ((b.0 - a.0) * (cy - a.1) - (b.1 - a.1) * (cx - a.0)) * area.signum() >= 0.0
                });
                if inside {
                    self.set(px, py, rgb);
                }
            }
        }
    }

    /// The polygon's outline.
    pub fn outline(&mut self, poly: &[(f64, f64)], rgb: Rgb) {
        for i in 0..poly.len() {
            let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
            self.line(
                (a.0.round() as i64, a.1.round() as i64),
                (b.0.round() as i64, b.1.round() as i64),
                rgb,
            );
        }
    }

    /// An arrow from `a` to `b` with a head of `head` pixels.
    pub fn arrow(&mut self, a: (f64, f64), b: (f64, f64), head: f64, rgb: Rgb) {
        let r = |p: (f64, f64)| (p.0.round() as i64, p.1.round() as i64);
        self.line(r(a), r(b), rgb);
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len = (dx * dx + dy * dy).sqrt().max(1e-9);
        let (ux, uy) = (dx / len, dy / len);
        for side in [-1.0, 1.0] {
            let tip = (
                b.0 - head * (ux - side * 0.5 * uy),
                b.1 - head * (uy + side * 0.5 * ux),
            );
            self.line(r(b), r(tip), rgb);
        }
    }

    pub fn save_png(&self, path: &Path) -> Result<()> {
        crate::io::write_atomic(path, &self.encode_png(path)?)
    }

    /// The PNG file's bytes (`path` names it in an error).
    pub fn encode_png(&self, path: &Path) -> Result<Vec<u8>> {
        let mut bytes = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut bytes, self.width as u32, self.height as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let encode = |e: png::EncodingError| Error::Format {
                path: path.to_path_buf(),
                msg: format!("cannot encode PNG: {e}"),
            };
            let mut writer = enc.write_header().map_err(encode)?;
            writer.write_image_data(&self.px).map_err(encode)?;
        }
        Ok(bytes)
    }
}
