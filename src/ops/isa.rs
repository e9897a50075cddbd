//! The vector instruction set the native kernels are compiled for, detected at run time.

use std::sync::OnceLock;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F, with the AVX2 and FMA every such CPU has (the GEMM's 12 x 32 blocks, 24 zmm
    /// accumulators).
    Avx512,
    /// AVX2 with FMA (6 x 16 blocks, 12 ymm accumulators).
    Avx2,
    /// Whatever the target compiles for: the GEMM multiplies then adds (the maths of
    /// `ops::math` still uses fused multiply-adds, in software where the CPU has none).
    Portable,
}

impl Isa {
    /// The widest this CPU runs, detected once.
    pub fn detect() -> Self {
        static ISA: OnceLock<Isa> = OnceLock::new();
        *ISA.get_or_init(|| {
            [Isa::Avx512, Isa::Avx2]
                .into_iter()
                .find(|isa| isa.runs_here())
                .unwrap_or(Isa::Portable)
        })
    }

    /// Whether this CPU has the features of `self`'s kernels.
    pub fn runs_here(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            match self {
                Isa::Avx512 => is_x86_feature_detected!("avx512f") && Isa::Avx2.runs_here(),
                Isa::Avx2 => is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"),
                Isa::Portable => true,
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self == Isa::Portable
        }
    }
}
