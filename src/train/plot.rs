//! Loss curves as PNG: training loss (blue) and validation loss (red) against the step, on a
//! log10 axis, with grid lines at every power of ten. No text: the JSONL beside it has the
//! numbers.

use crate::raster::Canvas;

const W: usize = 800;
const H: usize = 400;
const MARGIN: usize = 30;

/// Draws `(step, loss)` series; non-positive losses are skipped.
pub fn loss_plot(train: &[(u64, f64)], val: &[(u64, f64)]) -> Canvas {
    let mut c = Canvas::new(W, H, [255, 255, 255]);
    let all = train.iter().chain(val).filter(|p| p.1 > 0.0);
    let (mut lo, mut hi, mut last) = (f64::INFINITY, f64::NEG_INFINITY, 1u64);
    for &(s, l) in all {
        lo = lo.min(l.log10());
        hi = hi.max(l.log10());
        last = last.max(s);
    }
    if !lo.is_finite() {
        lo = -1.0;
        hi = 0.0;
    }
    let (lo, hi) = (lo.floor(), hi.ceil().max(lo.floor() + 1.0));
    let to_px = |s: u64, l: f64| -> (i64, i64) {
        let x = MARGIN as f64 + (W - 2 * MARGIN) as f64 * s as f64 / last as f64;
        let y = (H - MARGIN) as f64 - (H - 2 * MARGIN) as f64 * (l.log10() - lo) / (hi - lo);
        (x.round() as i64, y.round() as i64)
    };
    let grey = [200, 200, 200];
    let mut decade = lo;
    while decade <= hi {
        let (_, y) = to_px(0, 10f64.powf(decade));
        c.line((MARGIN as i64, y), ((W - MARGIN) as i64, y), grey);
        decade += 1.0;
    }
    c.line(
        (MARGIN as i64, MARGIN as i64),
        (MARGIN as i64, (H - MARGIN) as i64),
        [0, 0, 0],
    );
    c.line(
        (MARGIN as i64, (H - MARGIN) as i64),
        ((W - MARGIN) as i64, (H - MARGIN) as i64),
        [0, 0, 0],
    );
    for (series, rgb) in [(train, [40, 90, 200]), (val, [210, 40, 40])] {
        let pts: Vec<(i64, i64)> = series
            .iter()
            .filter(|p| p.1 > 0.0)
            .map(|&(s, l)| to_px(s, l))
            .collect();
        for w in pts.windows(2) {
            c.line(w[0], w[1], rgb);
        }
        if let [p] = pts[..] {
            c.set(p.0, p.1, rgb);
        }
    }
    c
}
