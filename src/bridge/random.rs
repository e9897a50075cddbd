//! Philox4x32-10, the counter-based generator of the sampler's noise (SPEC.md section 7), and
//! its WGSL twin (`shaders/random.wgsl`). Counter-based: any element's noise is a pure function
//! of (seed, counter), so chains, batches and backends never change what a seed draws.

use crate::backend::Device;
use crate::error::{Error, Result};
use crate::gpu::{Access, Kernel};
use crate::shaders;
use crate::tensor::Tensor;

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

static STREAM: Kernel = Kernel {
    shader: &shaders::RANDOM,
    entry: "philox_stream",
    bindings: &[Access::ReadWrite],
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

/// The raw stream: philox((i, c1, c2, c3), key) for i in 0..len, 4 words each, `[len, 4]`.
pub fn stream(dev: &Device, len: usize, c: [u32; 3], key: [u32; 2]) -> Result<Tensor<u32>> {
    match dev {
        Device::Cpu(_) => {
            let words: Vec<u32> = (0..len as u32)
                .flat_map(|i| philox4x32_10([i, c[0], c[1], c[2]], key))
                .collect();
            dev.upload(&words, &[len, 4])
        }
        Device::Gpu(ctx) => {
            let bytes = (len * 16) as u64;
            if bytes > ctx.max_binding() {
                return Err(Error::InvalidConfig(format!(
                    "a stream of {len} counters exceeds one storage binding"
                )));
            }
            let out = Device::output_gpu::<u32>(ctx, &[len, 4]);
            let params = Params {
                len: len as u32,
                c1: c[0],
                c2: c[1],
                c3: c[2],
                key,
                _pad: [0; 2],
            };
            let range = out.gpu_range().expect("gpu tensor");
            ctx.dispatch(
                &STREAM,
                &params,
                &[range],
                ctx.grid((len as u32).div_ceil(64)),
            );
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::philox4x32_10;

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
