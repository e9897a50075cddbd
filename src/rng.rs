//! The sampler's noise (SPEC.md section 7): Philox4x32-10, uniforms, and Box-Muller normals with
//! polynomial ln and cos, the same functions as `shaders/philox.wgsl` (not the builtins, whose
//! accuracy differs between GPUs). Counter-based: any element's noise is a pure function of
//! (seed, counter), so chains, batches and backends never change what a seed draws. The u32
//! stream is bit-identical on every backend; normals agree to about 1e-6.

use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::error::{Error, Result};
use crate::gpu::{Access, Kernel};
use crate::shaders;

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

/// Philox4x32 with 10 rounds.
pub fn philox4x32_10(counter: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let mut c = counter;
    let mut k = key;
    for _ in 0..10 {
        let p0 = M0 as u64 * c[0] as u64;
        let p1 = M1 as u64 * c[2] as u64;
        c = [
            (p1 >> 32) as u32 ^ c[1] ^ k[0],
            p1 as u32,
            (p0 >> 32) as u32 ^ c[3] ^ k[1],
            p0 as u32,
        ];
        k = [k[0].wrapping_add(W0), k[1].wrapping_add(W1)];
    }
    c
}

/// The key of a 64-bit seed: (low 32 bits, high 32 bits).
pub fn key_of(seed: u64) -> [u32; 2] {
    [seed as u32, (seed >> 32) as u32]
}

/// A seeded stream of uniform draws on the host (Philox: the same seed gives the same draws
/// everywhere): the simulator's rooms and shuffles, and tests.
pub struct Draw {
    key: [u32; 2],
    stream: u32,
    counter: u32,
}

impl Draw {
    /// Streams of one seed are independent (rooms use 1, shuffles 2).
    pub fn new(seed: u64, stream: u32) -> Self {
        Self {
            key: key_of(seed),
            stream,
            counter: 0,
        }
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn unit(&mut self) -> f64 {
        let r = philox4x32_10([self.counter, self.stream, 0, 0], self.key);
        self.counter += 1;
        ((r[0] as u64) << 21 ^ (r[1] as u64 >> 11)) as f64 / (1u64 << 53) as f64
    }

    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform in 0..n (n > 0).
    pub fn index(&mut self, n: usize) -> usize {
        ((self.unit() * n as f64) as usize).min(n.saturating_sub(1))
    }
}

/// Uniform in (0, 1) from the top 24 bits: (x >> 8) 2^-24 + 2^-25 (x near 2^32 rounds to 1.0,
/// where ln gives 0 and the normal 0: finite either way).
pub fn uniform01(x: u32) -> f32 {
    (x >> 8) as f32 * 5.960_464_5e-8 + 2.980_232_2e-8
}

/// ln(u) for u > 0: u = 2^e m with m in [sqrt(1/2), sqrt(2)), ln m = 2 atanh((m-1)/(m+1)) by its
/// series to s^9 (|s| < 0.172: the next term is below 4e-10).
pub fn ln_poly(u: f32) -> f32 {
    let bits = u.to_bits();
    let mut e = ((bits >> 23) as i32 - 127) as f32;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    if m > std::f32::consts::SQRT_2 {
        m *= 0.5;
        e += 1.0;
    }
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let series =
        s * (2.0 + s2 * (0.666_666_7 + s2 * (0.4 + s2 * (0.285_714_3 + s2 * 0.222_222_22))));
    e * std::f32::consts::LN_2 + series
}

/// cos(2 pi u): reduced to a in [0, 1/4] by symmetry, then the Taylor series of cos to x^12
/// (x <= pi/2: the next term is below 1e-11).
pub fn cos_2pi_poly(u: f32) -> f32 {
    let mut a = (u - (u + 0.5).floor()).abs();
    let mut sign = 1.0;
    if a > 0.25 {
        a = 0.5 - a;
        sign = -1.0;
    }
    let x = a * std::f32::consts::TAU;
    let x2 = x * x;
    let c = 1.0
        + x2 * (-0.5
            + x2 * (0.041_666_668
                + x2 * (-0.001_388_888_9
                    + x2 * (2.480_158_7e-5 + x2 * (-2.755_732e-7 + x2 * 2.087_675_7e-9)))));
    sign * c
}

/// The standard normal of `counter` under `key`: Box-Muller on the first two words.
pub fn normal(counter: [u32; 4], key: [u32; 2]) -> f32 {
    let r = philox4x32_10(counter, key);
    (-2.0 * ln_poly(uniform01(r[0]))).sqrt() * cos_2pi_poly(uniform01(r[1]))
}

/// The same normal from the same two words in f64 with libm's ln and cos (the tests' reference,
/// and the host's draws where f32 is not needed, e.g. camera pose noise).
pub fn normal_f64(counter: [u32; 4], key: [u32; 2]) -> f64 {
    let r = philox4x32_10(counter, key);
    let (u0, u1) = (uniform01(r[0]) as f64, uniform01(r[1]) as f64);
    (-2.0 * u0.ln()).sqrt() * (std::f64::consts::TAU * u1).cos()
}

static STREAMS: Kernel = Kernel {
    shader: &shaders::RANDOM,
    entry: "streams",
    bindings: &[Access::ReadWrite, Access::ReadWrite],
};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    len: u32,
    c1: u32,
    c2: u32,
    c3: u32,
    key: [u32; 2],
    _pad: [u32; 2],
}

/// The raw streams for counters (i, c1, c2, c3), i in 0..len: the four Philox words `[len, 4]`
/// and the normal of each counter `[len]`.
pub fn streams(
    dev: &Device,
    len: usize,
    c: [u32; 3],
    key: [u32; 2],
) -> Result<(Tensor<u32>, Tensor<f32>)> {
    let counter = |i: usize| [i as u32, c[0], c[1], c[2]];
    match dev {
        Device::Cpu(_) => {
            let words: Vec<u32> = (0..len)
                .flat_map(|i| philox4x32_10(counter(i), key))
                .collect();
            let normals: Vec<f32> = (0..len).map(|i| normal(counter(i), key)).collect();
            Ok((
                dev.upload(&words, &[len, 4])?,
                dev.upload(&normals, &[len])?,
            ))
        }
        Device::Gpu(ctx) => {
            if (len * 16) as u64 > ctx.max_binding() {
                return Err(Error::InvalidConfig(format!(
                    "a stream of {len} counters exceeds one storage binding"
                )));
            }
            let words = Device::output_gpu::<u32>(ctx, &[len, 4]);
            let normals = Device::output_gpu::<f32>(ctx, &[len]);
            let params = Params {
                len: len as u32,
                c1: c[0],
                c2: c[1],
                c3: c[2],
                key,
                _pad: [0; 2],
            };
            let ranges = [
                words.gpu_range().expect("gpu tensor"),
                normals.gpu_range().expect("gpu tensor"),
            ];
            ctx.dispatch(
                &STREAMS,
                &params,
                &ranges,
                ctx.grid((len as u32).div_ceil(64)),
            );
            Ok((words, normals))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Known-answer vectors of Random123's kat_vectors for philox4x32 with 10 rounds.
    #[test]
    fn philox_matches_random123_known_answers() {
        assert_eq!(
            philox4x32_10([0; 4], [0; 2]),
            [0x6627_e8d5, 0xe169_c58d, 0xbc57_ac4c, 0x9b00_dbd8]
        );
        assert_eq!(
            philox4x32_10([u32::MAX; 4], [u32::MAX; 2]),
            [0x408f_276d, 0x41c8_3b0e, 0xa20b_c7c6, 0x6d54_51fd]
        );
        assert_eq!(
            philox4x32_10(
                [0x243f_6a88, 0x85a3_08d3, 0x1319_8a2e, 0x0370_7344],
                [0xa409_3822, 0x299f_31d0]
            ),
            [0xd16c_fe09, 0x94fd_cceb, 0x5001_e420, 0x2412_6ea1]
        );
    }
}

#[cfg(test)]
mod normal_tests {
    use super::*;

    #[test]
    fn polynomial_ln_and_cos_are_accurate() {
        for i in 1..=2000 {
            let u = i as f32 / 2001.0;
            assert!(
                (ln_poly(u) as f64 - (u as f64).ln()).abs() < 3e-7 * (1.0 + (u as f64).ln().abs()),
                "ln {u}"
            );
            let c = (std::f64::consts::TAU * u as f64).cos();
            assert!((cos_2pi_poly(u) as f64 - c).abs() < 5e-7, "cos {u}");
        }
        assert!((ln_poly(2.980_232_2e-8) as f64 - (2.980_232_2e-8f64).ln()).abs() < 1e-5);
    }

    #[test]
    fn normals_match_the_f64_formula_and_have_unit_moments() {
        let key = key_of(0x1234_5678_9abc_def0);
        let n = 200_000;
        let (mut sum, mut sq, mut worst) = (0.0f64, 0.0f64, 0.0f64);
        for i in 0..n {
            let c = [i, 7, 3, 0];
            let z = normal(c, key) as f64;
            worst = worst.max((z - normal_f64(c, key)).abs());
            sum += z;
            sq += z * z;
        }
        let mean = sum / n as f64;
        let var = sq / n as f64 - mean * mean;
        assert!(
            worst < 2e-6,
            "largest deviation from the f64 formula {worst:e}"
        );
        // 5 standard errors: sd(mean) = 1/sqrt(n), sd(var) = sqrt(2/n).
        assert!(mean.abs() < 5.0 / (n as f64).sqrt(), "mean {mean}");
        assert!(
            (var - 1.0).abs() < 5.0 * (2.0 / n as f64).sqrt(),
            "variance {var}"
        );
    }
}
