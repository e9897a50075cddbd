//! The arithmetic of the native EM fit, f32 (the `cpu` backend) or f64 (the reference), and
//! its three loops over points: the E-step of a chunk and the M-step's two weighted sums.
//!
//! The loops are written once, generically, over blocks of [`BLOCK`] points with one
//! accumulator per lane; f32 runs them on AVX2 registers where the CPU has AVX2 and FMA
//! (`real/avx2.rs`), operation for operation the generic ones, so a fit's bits do not depend on
//! the x86 CPU (a test holds the two to the bit; logarithms and square roots are libm's and
//! IEEE's, so the same C library is assumed). Lanes are summed in a fixed tree.

#[cfg(target_arch = "x86_64")]
mod avx2;

/// Points a loop takes at a time, one per vector lane.
pub const BLOCK: usize = 8;

/// A Gaussian's log-density in the form the E-step evaluates.
#[derive(Clone, Copy, Debug)]
pub struct Density<R> {
    pub mean: [R; 3],
    /// Lower triangle of L^-1 (Sigma = L L^T): p00, p10, p11, p20, p21, p22.
    pub prec: [R; 6],
    /// ln weight - ln det L - 1.5 ln(2 pi).
    pub log_norm: R,
}

impl<R: Real> Density<R> {
    /// ln(weight N(x; mean, Sigma)).
    #[inline(always)]
    pub fn at(&self, x: [R; 3]) -> R {
        let d = [
            x[0] - self.mean[0],
            x[1] - self.mean[1],
            x[2] - self.mean[2],
        ];
        let q = &self.prec;
        let y0 = q[0] * d[0];
        let y1 = q[1] * d[0] + q[2] * d[1];
        let y2 = q[3] * d[0] + q[4] * d[1] + q[5] * d[2];
        self.log_norm - R::of(0.5) * (y0 * y0 + y1 * y1 + y2 * y2)
    }
}

/// A chunk of points by axis, whole blocks, the first `valid` of them real (the rest pad).
#[derive(Clone, Copy)]
pub struct Points<'a, R> {
    pub axes: [&'a [R]; 3],
    pub valid: usize,
}

/// The arithmetic the native fit runs in.
pub trait Real:
    Copy
    + Send
    + Sync
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::AddAssign
{
    fn of(v: f64) -> Self;
    fn f64(self) -> f64;
    fn sqrt(self) -> Self;
    fn ln(self) -> Self;
    /// e^x. In f32 the native kernels' own (`ops::math`, the same bits on every CPU and C
    /// library, and on vector registers); libm's in f64.
    fn exp(self) -> Self;

    /// The E-step of a chunk: for each live component `(j, density)`, the responsibilities
    /// of the points in `rows[j * len..][..len]` (0 on the padding); returns the sum of the
    /// real points' log-likelihoods. Each point's log-densities are shifted by their largest
    /// before the exponentials, so one e^x per point and component serves both the
    /// log-sum-exp and the responsibilities.
    fn e_chunk(x: Points<Self>, live: &[(usize, Density<Self>)], rows: &mut [Self]) -> Self {
        generic::e_chunk(x, live, rows)
    }

    /// Sum r, sum r x, sum r y, sum r z over the chunk (`r` 0 on the padding).
    fn mass_sums(x: Points<Self>, r: &[Self]) -> [Self; 4] {
        generic::mass_sums(x, r)
    }

    /// Sum r d d^T with d = x - mean (c00, c10, c11, c20, c21, c22) over the chunk.
    fn scatter_sums(x: Points<Self>, r: &[Self], mean: [Self; 3]) -> [Self; 6] {
        generic::scatter_sums(x, r, mean)
    }
}

/// Every loop, generic or AVX2, takes whole blocks and `r` as long as the axes.
fn check_blocks<R>(x: &Points<R>, r: usize) {
    let len = x.axes[0].len();
    assert!(
        len.is_multiple_of(BLOCK) && r == len && x.axes.iter().all(|a| a.len() == len),
        "EM loops take whole blocks of {BLOCK}: axes {:?}, rows {r}",
        x.axes.map(|a| a.len())
    );
}

impl Real for f32 {
    fn of(v: f64) -> Self {
        v as f32
    }
    fn f64(self) -> f64 {
        self as f64
    }
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    fn ln(self) -> Self {
        f32::ln(self)
    }
    #[inline(always)]
    fn exp(self) -> Self {
        crate::ops::math::exp_f32(self)
    }

    fn e_chunk(x: Points<Self>, live: &[(usize, Density<Self>)], rows: &mut [Self]) -> Self {
        #[cfg(target_arch = "x86_64")]
        if avx2::runs_here() {
            // SAFETY: the CPU has the features the function is compiled for.
            return unsafe { avx2::e_chunk(x, live, rows) };
        }
        generic::e_chunk(x, live, rows)
    }

    fn mass_sums(x: Points<Self>, r: &[Self]) -> [Self; 4] {
        #[cfg(target_arch = "x86_64")]
        if avx2::runs_here() {
            // SAFETY: as in `e_chunk`.
            return unsafe { avx2::mass_sums(x, r) };
        }
        generic::mass_sums(x, r)
    }

    fn scatter_sums(x: Points<Self>, r: &[Self], mean: [Self; 3]) -> [Self; 6] {
        #[cfg(target_arch = "x86_64")]
        if avx2::runs_here() {
            // SAFETY: as in `e_chunk`.
            return unsafe { avx2::scatter_sums(x, r, mean) };
        }
        generic::scatter_sums(x, r, mean)
    }
}

impl Real for f64 {
    fn of(v: f64) -> Self {
        v
    }
    fn f64(self) -> f64 {
        self
    }
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    fn ln(self) -> Self {
        f64::ln(self)
    }
    fn exp(self) -> Self {
        f64::exp(self)
    }
}

/// `a > b ? a : b`: NaN in `b` passes on (as `maxps` does with `b` second).
#[inline(always)]
pub fn max<R: Real>(a: R, b: R) -> R {
    if a > b {
        a
    } else {
        b
    }
}

/// The lanes' sum in a fixed tree.
#[inline(always)]
pub fn lane_sum<R: Real>(l: [R; BLOCK]) -> R {
    ((l[0] + l[1]) + (l[2] + l[3])) + ((l[4] + l[5]) + (l[6] + l[7]))
}

/// Below every log-density: the running maximum's start (and a dead component's log_norm).
pub const LOWEST: f64 = -3.0e38;

/// The loops in any arithmetic, lane by lane.
pub mod generic {
    use super::{check_blocks, lane_sum, max, Density, Points, Real, BLOCK, LOWEST};

    pub fn e_chunk<R: Real>(x: Points<R>, live: &[(usize, Density<R>)], rows: &mut [R]) -> R {
        check_blocks(&x, x.axes[0].len());
        let (zero, one) = (R::of(0.0), R::of(1.0));
        let len = x.axes[0].len();
        let mut e = vec![[zero; BLOCK]; live.len()];
        let mut total = [zero; BLOCK];
        for b in (0..len).step_by(BLOCK) {
            let mut best = [R::of(LOWEST); BLOCK];
            for (l, (_, d)) in e.iter_mut().zip(live) {
                for p in 0..BLOCK {
                    let i = b + p;
                    l[p] = d.at([x.axes[0][i], x.axes[1][i], x.axes[2][i]]);
                    best[p] = max(best[p], l[p]);
                }
            }
            let mut sum = [zero; BLOCK];
            for l in e.iter_mut() {
                for p in 0..BLOCK {
                    l[p] = (l[p] - best[p]).exp();
                    sum[p] += l[p];
                }
            }
            let mut inv = [zero; BLOCK];
            for p in 0..x.valid.saturating_sub(b).min(BLOCK) {
                total[p] += best[p] + sum[p].ln();
                inv[p] = one / sum[p];
            }
            for (l, &(j, _)) in e.iter().zip(live) {
                for p in 0..BLOCK {
                    rows[j * len + b + p] = l[p] * inv[p];
                }
            }
        }
        lane_sum(total)
    }

    pub fn mass_sums<R: Real>(x: Points<R>, r: &[R]) -> [R; 4] {
        check_blocks(&x, r.len());
        let mut acc = [[R::of(0.0); BLOCK]; 4];
        for (i, &ri) in r.iter().enumerate() {
            let p = i % BLOCK;
            acc[0][p] += ri;
            for a in 0..3 {
                acc[a + 1][p] += ri * x.axes[a][i];
            }
        }
        acc.map(lane_sum)
    }

    pub fn scatter_sums<R: Real>(x: Points<R>, r: &[R], m: [R; 3]) -> [R; 6] {
        check_blocks(&x, r.len());
        let mut acc = [[R::of(0.0); BLOCK]; 6];
        for (i, &ri) in r.iter().enumerate() {
            let p = i % BLOCK;
            let d = [
                x.axes[0][i] - m[0],
                x.axes[1][i] - m[1],
                x.axes[2][i] - m[2],
            ];
            let terms = [
                d[0] * d[0],
                d[1] * d[0],
                d[1] * d[1],
                d[2] * d[0],
                d[2] * d[1],
                d[2] * d[2],
            ];
            for (s, t) in terms.into_iter().enumerate() {
                acc[s][p] += ri * t;
            }
        }
        acc.map(lane_sum)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    type Chunk = ([Vec<f32>; 3], Vec<(usize, Density<f32>)>, Vec<f32>);

    /// A chunk of `n` points (padded to whole blocks), 3 live components of 4, responsibilities.
    fn chunk(n: usize, seed: u64) -> Chunk {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let len = n.div_ceil(BLOCK) * BLOCK;
        let axes = std::array::from_fn(|_| (0..len).map(|_| rng.random_range(-0.3..0.3)).collect());
        let live = [0usize, 2, 3]
            .map(|j| {
                let d = Density {
                    mean: std::array::from_fn(|_| rng.random_range(-0.2..0.2)),
                    prec: std::array::from_fn(|i| match i {
                        0 | 2 | 5 => rng.random_range(5.0..80.0),
                        _ => rng.random_range(-20.0..20.0),
                    }),
                    log_norm: rng.random_range(-2.0..6.0),
                };
                (j, d)
            })
            .to_vec();
        let r = (0..len)
            .map(|i| {
                if i < n {
                    rng.random_range(0.0..1.0)
                } else {
                    0.0
                }
            })
            .collect();
        (axes, live, r)
    }

    /// Every f32 loop on this CPU's widest path gives the generic loop's bits: ragged chunk
    /// lengths, a far point (its densities underflow), and the padding's zeros.
    #[test]
    fn the_em_loops_give_the_generic_bits() {
        #[cfg(target_arch = "x86_64")]
        let vector = avx2::runs_here();
        #[cfg(not(target_arch = "x86_64"))]
        let vector = false;
        if !vector {
            eprintln!(
                "no AVX2 with FMA here: the f32 loops are the generic ones, nothing to compare"
            );
            return;
        }
        for (n, seed) in [(1, 1), (7, 2), (8, 3), (61, 4), (2048, 5)] {
            let (mut axes, live, r) = chunk(n, seed);
            axes[0][0] = 40.0;
            let x = Points {
                axes: [&axes[0][..], &axes[1][..], &axes[2][..]],
                valid: n,
            };
            let len = axes[0].len();
            let (mut got, mut want) = (vec![f32::NAN; 4 * len], vec![f32::NAN; 4 * len]);
            let lg = f32::e_chunk(x, &live, &mut got);
            let lw = generic::e_chunk(x, &live, &mut want);
            assert_eq!(lg.to_bits(), lw.to_bits(), "log-likelihood, n = {n}");
            for &(j, _) in &live {
                let (g, w) = (&got[j * len..][..len], &want[j * len..][..len]);
                assert!(
                    g.iter().zip(w).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "responsibilities of {j}, n = {n}"
                );
                assert!(w[n..].iter().all(|&v| v == 0.0), "padding, n = {n}");
            }
            let bits = |v: &[f32]| v.iter().map(|s| s.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&f32::mass_sums(x, &r)),
                bits(&generic::mass_sums(x, &r))
            );
            let m = [0.01, -0.02, 0.03];
            assert_eq!(
                bits(&f32::scatter_sums(x, &r, m)),
                bits(&generic::scatter_sums(x, &r, m))
            );
        }
    }

    /// Responsibilities sum to 1 per real point, and the log-likelihood is the f64 one.
    #[test]
    fn the_e_step_normalises() {
        let n = 61;
        let (axes, live, _) = chunk(n, 9);
        let x = Points {
            axes: [&axes[0][..], &axes[1][..], &axes[2][..]],
            valid: n,
        };
        let len = axes[0].len();
        let mut rows = vec![0.0f32; 4 * len];
        let ll = f32::e_chunk(x, &live, &mut rows);
        let mut want = 0.0f64;
        for i in 0..n {
            let s: f32 = live.iter().map(|&(j, _)| rows[j * len + i]).sum();
            assert!(
                (s - 1.0).abs() < 1e-6,
                "point {i}: responsibilities sum to {s}"
            );
            let p: f64 = live
                .iter()
                .map(|(_, d)| {
                    let d64 = Density {
                        mean: d.mean.map(f64::from),
                        prec: d.prec.map(f64::from),
                        log_norm: d.log_norm as f64,
                    };
                    d64.at(std::array::from_fn(|a| axes[a][i] as f64)).exp()
                })
                .sum();
            want += p.ln();
        }
        // f32 log-densities of a few nats to ~1e-6 relative, summed over 61 points.
        assert!(
            ((ll as f64) - want).abs() < 1e-4 * want.abs().max(1.0),
            "{ll} against {want}"
        );
    }
}
