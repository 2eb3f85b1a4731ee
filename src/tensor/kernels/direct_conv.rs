//! Direct convolution for `f32`, without a column matrix: the forward pass, the stride-1
//! input gradient (through [`super::conv`]'s flipped-kernel rewrite, a forward convolution),
//! the strided input gradient, which is also the forward of a transposed convolution
//! ([`conv_input_grad_with`]: one stride-1 correlation per stride phase), and the weight
//! gradient ([`conv_weight_grad_with`]: a reduction over output positions, below).
//!
//! `y[n, o, od, oh, ow] = bias[o] + Σ_{c,a,b,e} w[o, c, a, b, e] · xp[n, c, od·sd + a·dd,
//! oh·sh + b·dh, ow·sw + e·dw]`, where `xp` is the input with its zero padding made explicit.
//!
//! ## Why
//! im2col writes every input value `kD·kH·kW / (sD·sH·sW)` times into a column buffer and the
//! GEMM reads it back; on the 2-core machine this crate is tuned on, copying runs at
//! 20–40 GB/s even inside L2, so for the ResNet stem (7×7 stride 2, `K = 588`) the copy
//! alone was a fifth of the forward time. Here the micro-kernel reads the (padded) input in
//! place.
//!
//! ## Instruction sets
//! The micro-kernel (`kernel`) is written once, generic over a small SIMD trait
//! (`Simd`: splat, unaligned load / store, fused multiply–add, add, and a load / store of
//! the first `n` lanes), and instantiated per [`Isa`]:
//!
//! | [`Isa`] | vector | lanes | block `MR × NV` | accumulators + inputs + broadcast | registers |
//! |---|---|---|---|---|---|
//! | `Avx512` (x86-64 AVX-512F) | `__m512` | 16 | 8 × 3 | 24 + 3 + 1 | 32 zmm |
//! | `Avx2` (x86-64 AVX2 + FMA) | `__m256` | 8 | 6 × 2 | 12 + 2 + 1 | 16 ymm |
//! | `Neon` (aarch64) | `float32x4_t` | 4 | 8 × 3 | 24 + 3 + 1 | 32 q |
//! | `Scalar` (portable Rust) | `[f32; 4]` | 4 | 8 × 3 | — | — |
//!
//! AVX2's block was measured (`cargo bench --bench direct_conv`, 18 shapes, AVX2 time over
//! AVX-512 time in the same runs, best of 14; 2026-12-20 on the Zen 5 VM below, shared):
//! 6 × 2 median 1.43× (0.93–1.93), 5 × 2 1.70×, 4 × 2 1.80×, 4 × 3 2.12× (up to 3.2×: its
//! 12 + 3 + 1 = 16 vectors left the compiler no spare register, and it spilled an accumulator
//! in the inner loop). NEON's block is chosen, not measured (no ARM machine): AVX-512's, as
//! NEON has 32 vector registers too.
//!
//! Each instantiation is compiled with its target features enabled (`#[target_feature]` on
//! the entry of every `MR × NV` block kernel, the trait's methods inlined into it), and runs
//! only when the CPU reports them (`is_x86_feature_detected!` / `is_aarch64_feature_detected!`).
//! The direct path uses the best one the CPU has ([`selected_isa`]); the environment variable
//! `RESFLOW_SIMD` = `avx512` | `avx2` | `neon` | `scalar` | `auto` (read once) picks another,
//! falling back to the best one when the CPU cannot run the one asked for. `Scalar` is never
//! chosen by itself: a CPU without AVX2 or NEON keeps im2col + GEMM (the scalar kernel took
//! 298 ms for `posenet_fwd` at 208×64 where AVX-512 took 10, one run each). It exists for
//! `RESFLOW_SIMD=scalar` and for tests: it has NEON's lane count and blocking, so on an x86
//! machine it runs NEON's block layout (width blocks, row tails, channel blocks). The
//! `*_with` functions ([`conv_forward_with`], [`conv_input_grad_with`]) take the instruction
//! set explicitly, so one test process checks every path its CPU can run.
//!
//! Tested (`tests/all/tensor_conv.rs`): the AVX-512, AVX2 and scalar paths on a 2-core AMD
//! EPYC VM (Zen 5, AVX-512F/BW/VL and AVX2 + FMA), each against the f64 loops and bit for
//! bit against the others. The NEON path has been neither run nor compiled (no aarch64
//! target was installed); its kernel is the same generic body, and its block layout is the
//! one the scalar path runs.
//!
//! ## How
//! - `xp` is built once per call: per image and channel, each padded row is stored as `sw`
//!   *phases* of `Wq = ⌈Wp/sw⌉` values, phase `φ` holding padded columns `φ, φ+sw, …`. The
//!   input column of output `ow` and width tap `e` is then `(e·dw mod sw, ow + ⌊e·dw/sw⌋)`:
//!   consecutive outputs read consecutive floats, whatever the stride.
//! - A block of the output is `MR` output channels × `L·NV` consecutive `ow` (`NV` vectors of
//!   `L` lanes, table above), held in `MR·NV` registers over the whole reduction
//!   `K = Cin·kD·kH·kW`: per tap, `NV` unaligned loads of input, `MR` broadcast weights
//!   (packed `K × MR` per channel block) and `MR·NV` fused multiply–adds. The last vector of
//!   a row is stored through its first lanes only (AVX-512 lane mask, AVX2 `vmaskmovps`,
//!   elsewhere a copy through the stack); lanes past the row read (and discard) whatever
//!   follows it in `xp`, which ends with slack for that, and are never written.
//! - Tasks are output rows `(n, od, oh)`, spread over the rayon pool; each writes only its row
//!   of every output channel.
//!
//! The sums run over `(c, a, b, e)` in the same order for every output, in f32 with one
//! fused multiply–add per tap, whatever the instruction set, so every [`Isa`] gives the same
//! bits (the tests check that), and the results differ from the im2col + GEMM path only by
//! rounding (tests compare both with an f64 reference).
//!
//! ## Weight gradient
//! `dw[o, c, a, b, e] = Σ_n Σ_{od,oh,ow} dy[n, o, od, oh, ow] · xp[n, c, od·sd + a·dd,
//! oh·sh + b·dh, ow·sw + e·dw]`: per `(o, K column)` a dot product over all `N·P` output
//! positions, so the lanes run along the output width instead (lanes = consecutive `ow`,
//! whose inputs are consecutive in `xp` for every column, as above):
//!
//! | [`Isa`] | lanes | block `mr × nk` | accumulators + input + `dy` | registers |
//! |---|---|---|---|---|
//! | `Avx512` | 16 | 4 × 6 | 24 + 6 + 1 | 32 zmm |
//! | `Avx2` | 8 | 6 × 2 | 12 + 2 + 1 | 16 ymm |
//! | `Neon`, `Scalar` | 4 | 4 × 6 | 24 + 6 + 1 | 32 q |
//!
//! - A block is `mr` output channels × `nk` columns `(c, a, b, e)` of `K` (both cut as evenly
//!   as possible, as the forward's channel blocks), held in `mr·nk` vector accumulators over
//!   a chunk of output rows: per vector of `L` outputs, `nk` loads of input kept in
//!   registers, `mr` loads of `dy` streamed through, `mr·nk` fused multiply–adds. A row's last
//!   `Wo mod L` outputs are loaded through their first lanes only, both operands (zeros
//!   elsewhere, which add exactly 0); nothing past a row is read. At the end of the chunk each
//!   accumulator's lanes are summed in lane order.
//! - The `N·Do·Ho` output rows are cut into chunks of whole rows, about 4096 positions each,
//!   from the geometry alone; tasks are (chunk, block of output channels) pairs spread over
//!   the rayon pool, each writing its rows of its chunk's partial `dW`, and `dW` is the sum
//!   of the partials in chunk order. The result is the same bits whatever the thread count
//!   (the tests check that); it depends on the lane count (the order of the sums), so the
//!   instruction sets differ by rounding only, each checked against the f64 loops.
//! - The padding is `xp`'s (the forward's padded input).
//! - It runs where [`suits_weight_grad_for`] says: few output channels at high resolution,
//!   where the GEMM `dy · colᵀ` is skinny and deep.

use std::mem::MaybeUninit;
use std::sync::OnceLock;

use rayon::prelude::*;

use super::conv::{
    ConvGeom, SharedPtr, check_lens, conv_out_size, flip_transpose_kernel, flipped_geometry,
};

// ---------------------------------------------------------------------------------------------
// instruction sets

/// An instruction set the direct kernel is built for (see the module doc's table).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Isa {
    /// x86-64 with AVX-512F: 16 lanes, blocks of 8 channels × 3 vectors.
    Avx512,
    /// x86-64 with AVX2 and FMA: 8 lanes, blocks of 6 channels × 2 vectors.
    Avx2,
    /// aarch64 NEON: 4 lanes, blocks of 8 channels × 3 vectors.
    Neon,
    /// Portable Rust on `[f32; 4]` with NEON's blocking; for tests and `RESFLOW_SIMD=scalar`.
    Scalar,
}

/// The register block of an [`Isa`]: `mr` output channels × `nv` vectors of `lanes` floats.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Blocking {
    /// `f32` lanes per vector.
    pub lanes: usize,
    /// Output channels per block (`MR`).
    pub mr: usize,
    /// Vectors per block along the output width (`NV`).
    pub nv: usize,
}

/// The register block of the weight gradient on an [`Isa`] ([`conv_weight_grad_with`]):
/// `mr` output channels × `nk` columns of `K = Cin·kD·kH·kW`, one vector of `lanes` output
/// positions each.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GradBlocking {
    /// `f32` lanes per vector (output positions summed at once).
    pub lanes: usize,
    /// Output channels per block (`dy` vectors streamed through).
    pub mr: usize,
    /// Columns `(c, a, b, e)` of `K` per block (input vectors held in registers).
    pub nk: usize,
}

/// The widest blocks over all instruction sets (fixed-size scratch in the kernel).
const MAX_LANES: usize = 16;
const MAX_MR: usize = 8;
const MAX_GNK: usize = 6;

impl Isa {
    /// Every instruction set, best first.
    pub const ALL: [Isa; 4] = [Isa::Avx512, Isa::Avx2, Isa::Neon, Isa::Scalar];

    /// The name `RESFLOW_SIMD` takes: `avx512`, `avx2`, `neon`, `scalar`.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Neon => "neon",
            Isa::Scalar => "scalar",
        }
    }

    /// The instruction set of a [`Isa::name`] (ASCII case ignored).
    pub fn parse(name: &str) -> Option<Isa> {
        Isa::ALL
            .into_iter()
            .find(|i| i.name().eq_ignore_ascii_case(name.trim()))
    }

    /// The register block (see the module doc for how it fits the register file).
    pub const fn blocking(self) -> Blocking {
        match self {
            Isa::Avx512 => Blocking {
                lanes: 16,
                mr: 8,
                nv: 3,
            },
            Isa::Avx2 => Blocking {
                lanes: 8,
                mr: 6,
                nv: 2,
            },
            Isa::Neon | Isa::Scalar => Blocking {
                lanes: 4,
                mr: 8,
                nv: 3,
            },
        }
    }

    /// The weight gradient's register block (see the module doc's second table).
    pub const fn grad_blocking(self) -> GradBlocking {
        match self {
            Isa::Avx512 => GradBlocking {
                lanes: 16,
                mr: 4,
                nk: 6,
            },
            Isa::Avx2 => GradBlocking {
                lanes: 8,
                mr: 6,
                nk: 2,
            },
            Isa::Neon | Isa::Scalar => GradBlocking {
                lanes: 4,
                mr: 4,
                nk: 6,
            },
        }
    }

    /// Whether this CPU runs it (and this build has it: `Neon` only on aarch64, the x86 ones
    /// only on x86-64). `is_*_feature_detected!` caches the CPU's answer.
    pub fn is_supported(self) -> bool {
        match self {
            Isa::Avx512 => {
                #[cfg(target_arch = "x86_64")]
                {
                    std::arch::is_x86_feature_detected!("avx512f")
                }
                #[cfg(not(target_arch = "x86_64"))]
                {
                    false
                }
            }
            Isa::Avx2 => {
                #[cfg(target_arch = "x86_64")]
                {
                    std::arch::is_x86_feature_detected!("avx2")
                        && std::arch::is_x86_feature_detected!("fma")
                }
                #[cfg(not(target_arch = "x86_64"))]
                {
                    false
                }
            }
            Isa::Neon => {
                #[cfg(target_arch = "aarch64")]
                {
                    std::arch::is_aarch64_feature_detected!("neon")
                }
                #[cfg(not(target_arch = "aarch64"))]
                {
                    false
                }
            }
            Isa::Scalar => true,
        }
    }
}

/// Every instruction set this CPU runs, best first; always ends with [`Isa::Scalar`].
pub fn supported_isas() -> Vec<Isa> {
    Isa::ALL.into_iter().filter(|i| i.is_supported()).collect()
}

/// The best SIMD instruction set this CPU runs (never [`Isa::Scalar`]), if any.
pub fn best_isa() -> Option<Isa> {
    Isa::ALL
        .into_iter()
        .find(|&i| i != Isa::Scalar && i.is_supported())
}

/// The instruction set a `RESFLOW_SIMD` value selects: unset, empty or `auto` → [`best_isa`];
/// a name ([`Isa::name`]) → that one if the CPU runs it, else [`best_isa`] (an unknown name
/// too). `None`: no SIMD, the direct path is off.
pub fn isa_for_setting(setting: Option<&str>) -> Option<Isa> {
    let Some(s) = setting.map(str::trim).filter(|s| !s.is_empty()) else {
        return best_isa();
    };
    match Isa::parse(s) {
        Some(i) if i.is_supported() => Some(i),
        _ => best_isa(),
    }
}

/// The instruction set the direct path of [`super::conv`] uses: `RESFLOW_SIMD` (read once)
/// through [`isa_for_setting`]. When the variable asks for something this CPU cannot run,
/// one line on stderr says what runs instead.
pub fn selected_isa() -> Option<Isa> {
    static SELECTED: OnceLock<Option<Isa>> = OnceLock::new();
    *SELECTED.get_or_init(|| {
        let setting = std::env::var("RESFLOW_SIMD").ok();
        let isa = isa_for_setting(setting.as_deref());
        if let Some(s) = setting.as_deref().map(str::trim)
            && !s.is_empty()
            && !s.eq_ignore_ascii_case("auto")
            && Isa::parse(s) != isa
        {
            eprintln!(
                "RESFLOW_SIMD={s:?}: not an instruction set this CPU runs ({}); the direct \
                 convolution uses {}",
                supported_isas()
                    .iter()
                    .map(|i| i.name())
                    .collect::<Vec<_>>()
                    .join(", "),
                isa.map_or("none (im2col + GEMM)", Isa::name)
            );
        }
        isa
    })
}

/// Whether this CPU can run the direct kernel: some instruction set is selected
/// ([`selected_isa`]; without AVX-512, AVX2 + FMA or NEON only under `RESFLOW_SIMD=scalar`).
pub fn available() -> bool {
    selected_isa().is_some()
}

/// One instruction set as the kernel sees it: vectors of `LANES` floats.
///
/// # Safety
/// Every method may only run on a CPU that has `Self::ISA` ([`Isa::is_supported`]); the
/// pointer arguments must be valid for the floats named.
trait Simd {
    const ISA: Isa;
    const LANES: usize = Self::ISA.blocking().lanes;
    const MR: usize = Self::ISA.blocking().mr;
    const NV: usize = Self::ISA.blocking().nv;
    /// The weight gradient's block ([`Isa::grad_blocking`]): output channels, `K` columns.
    const GMR: usize = Self::ISA.grad_blocking().mr;
    const GNK: usize = Self::ISA.grad_blocking().nk;
    type F32s: Copy;

    unsafe fn splat(v: f32) -> Self::F32s;
    /// `LANES` floats from `p` (unaligned).
    unsafe fn load(p: *const f32) -> Self::F32s;
    /// `LANES` floats to `p` (unaligned).
    unsafe fn store(p: *mut f32, v: Self::F32s);
    /// `a·b + c` with one rounding.
    unsafe fn fma(a: Self::F32s, b: Self::F32s, c: Self::F32s) -> Self::F32s;
    unsafe fn add(a: Self::F32s, b: Self::F32s) -> Self::F32s;

    /// The `n < LANES` floats at `p` in the first lanes, zeros in the others; reads nothing
    /// past `p + n`.
    #[inline(always)]
    unsafe fn load_first(p: *const f32, n: usize) -> Self::F32s {
        let mut buf = [0.0f32; MAX_LANES];
        // SAFETY: `p` has `n < LANES ≤ MAX_LANES` readable floats; `buf` has LANES.
        unsafe {
            std::ptr::copy_nonoverlapping(p, buf.as_mut_ptr(), n);
            Self::load(buf.as_ptr())
        }
    }

    /// Writes the first `n < LANES` lanes of `v` to `p`, nothing past `p + n`.
    #[inline(always)]
    unsafe fn store_first(p: *mut f32, v: Self::F32s, n: usize) {
        let mut buf = [0.0f32; MAX_LANES];
        // SAFETY: `buf` has LANES floats; `p` has `n` writable ones.
        unsafe {
            Self::store(buf.as_mut_ptr(), v);
            std::ptr::copy_nonoverlapping(buf.as_ptr(), p, n);
        }
    }

    /// [`kernel`]`::<Self, M, V>(job)`, compiled with this instruction set's features.
    ///
    /// # Safety
    /// The CPU has `Self::ISA`, `M ≤ MR`, `V ≤ NV`, and `job` obeys [`Block`]'s contract.
    unsafe fn block<const M: usize, const V: usize>(job: &Block);

    /// [`grad_kernel`]`::<Self, M, N>(job)`, compiled with this instruction set's features.
    ///
    /// # Safety
    /// The CPU has `Self::ISA`, `M ≤ GMR`, `N ≤ GNK`, and `job` obeys [`GradBlock`]'s
    /// contract.
    unsafe fn grad_block<const M: usize, const N: usize>(job: &GradBlock);
}

/// The `Simd::block` and `Simd::grad_block` entries of an instruction set: `#[target_feature]`
/// functions around the generic kernels, so that the kernels and the trait's
/// `#[inline(always)]` methods are compiled with those features.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
macro_rules! block_entry {
    ($isa:ty, $features:literal) => {
        #[inline]
        unsafe fn block<const M: usize, const V: usize>(job: &Block) {
            #[target_feature(enable = $features)]
            unsafe fn entry<const M: usize, const V: usize>(job: &Block) {
                // SAFETY: the caller's contract.
                unsafe { kernel::<$isa, M, V>(job) }
            }
            // SAFETY: the caller guarantees the CPU has these features.
            unsafe { entry::<M, V>(job) }
        }

        #[inline]
        unsafe fn grad_block<const M: usize, const N: usize>(job: &GradBlock) {
            #[target_feature(enable = $features)]
            unsafe fn entry<const M: usize, const N: usize>(job: &GradBlock) {
                // SAFETY: the caller's contract.
                unsafe { grad_kernel::<$isa, M, N>(job) }
            }
            // SAFETY: the caller guarantees the CPU has these features.
            unsafe { entry::<M, N>(job) }
        }
    };
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Block, GradBlock, Isa, Simd, grad_kernel, kernel};
    use std::arch::x86_64::*;

    pub(super) struct Avx512;

    impl Simd for Avx512 {
        const ISA: Isa = Isa::Avx512;
        type F32s = __m512;

        #[inline(always)]
        unsafe fn splat(v: f32) -> __m512 {
            // SAFETY (all methods): the trait's contract (AVX-512F, valid pointers).
            unsafe { _mm512_set1_ps(v) }
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m512 {
            unsafe { _mm512_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m512) {
            unsafe { _mm512_storeu_ps(p, v) }
        }
        #[inline(always)]
        unsafe fn fma(a: __m512, b: __m512, c: __m512) -> __m512 {
            unsafe { _mm512_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        unsafe fn add(a: __m512, b: __m512) -> __m512 {
            unsafe { _mm512_add_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn load_first(p: *const f32, n: usize) -> __m512 {
            // masked-off lanes are not read (no fault), and zeroed
            unsafe { _mm512_maskz_loadu_ps(((1u32 << n) - 1) as u16, p) }
        }
        #[inline(always)]
        unsafe fn store_first(p: *mut f32, v: __m512, n: usize) {
            unsafe { _mm512_mask_storeu_ps(p, ((1u32 << n) - 1) as u16, v) }
        }

        block_entry!(Avx512, "avx512f");
    }

    pub(super) struct Avx2;

    /// The AVX2 lane mask of the first `n` lanes (sign bit set).
    #[inline(always)]
    unsafe fn first_lanes(n: usize) -> __m256i {
        // SAFETY: the caller has AVX2.
        unsafe {
            _mm256_cmpgt_epi32(
                _mm256_set1_epi32(n as i32),
                _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
            )
        }
    }

    impl Simd for Avx2 {
        const ISA: Isa = Isa::Avx2;
        type F32s = __m256;

        #[inline(always)]
        unsafe fn splat(v: f32) -> __m256 {
            // SAFETY (all methods): the trait's contract (AVX2 + FMA, valid pointers).
            unsafe { _mm256_set1_ps(v) }
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m256 {
            unsafe { _mm256_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m256) {
            unsafe { _mm256_storeu_ps(p, v) }
        }
        #[inline(always)]
        unsafe fn fma(a: __m256, b: __m256, c: __m256) -> __m256 {
            unsafe { _mm256_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        unsafe fn add(a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_add_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn load_first(p: *const f32, n: usize) -> __m256 {
            // vmaskmovps: masked-off lanes are not accessed (no fault), and zeroed
            unsafe { _mm256_maskload_ps(p, first_lanes(n)) }
        }
        #[inline(always)]
        unsafe fn store_first(p: *mut f32, v: __m256, n: usize) {
            unsafe { _mm256_maskstore_ps(p, first_lanes(n), v) }
        }

        block_entry!(Avx2, "avx2,fma");
    }
}

#[cfg(target_arch = "aarch64")]
mod arm {
    use super::{Block, GradBlock, Isa, Simd, grad_kernel, kernel};
    use std::arch::aarch64::*;

    pub(super) struct Neon;

    // Not compiled where this was written (no aarch64 target): the arithmetic intrinsics may
    // be safe functions there, which would make some `unsafe` blocks below unneeded.
    #[allow(unused_unsafe)]
    impl Simd for Neon {
        const ISA: Isa = Isa::Neon;
        type F32s = float32x4_t;

        #[inline(always)]
        unsafe fn splat(v: f32) -> float32x4_t {
            // SAFETY (all methods): the trait's contract (NEON, valid pointers).
            unsafe { vdupq_n_f32(v) }
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> float32x4_t {
            unsafe { vld1q_f32(p) }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: float32x4_t) {
            unsafe { vst1q_f32(p, v) }
        }
        #[inline(always)]
        unsafe fn fma(a: float32x4_t, b: float32x4_t, c: float32x4_t) -> float32x4_t {
            // vfmaq_f32(acc, x, y) = acc + x·y, fused (FMLA)
            unsafe { vfmaq_f32(c, a, b) }
        }
        #[inline(always)]
        unsafe fn add(a: float32x4_t, b: float32x4_t) -> float32x4_t {
            unsafe { vaddq_f32(a, b) }
        }

        block_entry!(Neon, "neon");
    }
}

/// Portable Rust, 4 lanes as an array (the compiler may or may not vectorise it); fused
/// multiply–adds through `f32::mul_add`, a libm call where the build target has no FMA
/// (baseline x86-64), so this is slow: it is a reference and a test path, not a fast path.
struct Scalar;

impl Simd for Scalar {
    const ISA: Isa = Isa::Scalar;
    type F32s = [f32; 4];

    #[inline(always)]
    unsafe fn splat(v: f32) -> [f32; 4] {
        [v; 4]
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> [f32; 4] {
        // SAFETY: the caller gives 4 readable floats.
        unsafe { p.cast::<[f32; 4]>().read_unaligned() }
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: [f32; 4]) {
        // SAFETY: the caller gives 4 writable floats.
        unsafe { p.cast::<[f32; 4]>().write_unaligned(v) }
    }
    #[inline(always)]
    unsafe fn fma(a: [f32; 4], b: [f32; 4], c: [f32; 4]) -> [f32; 4] {
        std::array::from_fn(|i| a[i].mul_add(b[i], c[i]))
    }
    #[inline(always)]
    unsafe fn add(a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
        std::array::from_fn(|i| a[i] + b[i])
    }

    #[inline]
    unsafe fn block<const M: usize, const V: usize>(job: &Block) {
        // SAFETY: the caller's contract.
        unsafe { kernel::<Scalar, M, V>(job) }
    }

    #[inline]
    unsafe fn grad_block<const M: usize, const N: usize>(job: &GradBlock) {
        // SAFETY: the caller's contract.
        unsafe { grad_kernel::<Scalar, M, N>(job) }
    }
}

/// Floats of slack after a padded input: the widest block reads up to `lanes − 1` floats
/// past the last input value any output uses (see [`Block`]); this leaves a block to spare.
const SLACK: usize = 64;
const _: () = {
    let mut i = 0;
    while i < Isa::ALL.len() {
        let b = Isa::ALL[i].blocking();
        assert!(b.lanes * (b.nv + 1) <= SLACK && b.lanes <= MAX_LANES && b.mr <= MAX_MR);
        let gb = Isa::ALL[i].grad_blocking();
        assert!(gb.lanes == b.lanes && gb.mr <= 6 && gb.nk <= MAX_GNK && gb.mr * gb.nk <= 24);
        i += 1;
    }
};

/// Runs `row` with the kernel of `isa`.
///
/// # Safety
/// The CPU has `isa`, and `row` obeys [`Row::run`]'s contract.
unsafe fn run_row(isa: Isa, row: &Row) {
    // SAFETY: the caller's contract.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => row.run::<x86::Avx512>(),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => row.run::<x86::Avx2>(),
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => row.run::<arm::Neon>(),
            Isa::Scalar => row.run::<Scalar>(),
            other => unreachable!("direct conv: {other:?} is not built for this target"),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// when the direct path is taken

/// Whether the direct forward is the faster choice for this geometry, with the
/// instruction set the direct path uses ([`selected_isa`]; without one, `Scalar`'s lane
/// count, though then [`available`] is false). See [`suits_for`].
pub fn suits(g: &ConvGeom) -> bool {
    suits_for(selected_isa().unwrap_or(Isa::Scalar), g)
}

/// Whether the direct forward is the faster choice for this geometry on `isa` (the same
/// bounds for every instruction set but the row length):
/// - not a 1×1 stride-1 convolution (that is a plain GEMM on the input itself);
/// - `8 ≤ Cout ≤ 64`: im2col's cost is per `K × P` column entry and the GEMM's per
///   `Cout × K × P`, so the copy weighs most when `Cout` is small; from 128 output channels
///   on, im2col + GEMM was faster (below). Under 8 the AVX-512 register block is mostly
///   empty;
/// - `K = Cin·kD·kH·kW ≤ 2048` (a `K × MR` weight panel of ≤ 64 KiB, near L1) and rows of at
///   least one full vector (`lanes` outputs: 16 AVX-512, 8 AVX2, 4 NEON).
///
/// Measured with AVX-512 (`examples`-style timing, batch 4, 2 threads, best of 15, direct vs
/// im2col ms): stem 12→64 k7 s2 @416×128 20.2 vs 25.0; 6→16 k7 s2 @416×128 3.6 vs 6.4; 3×3
/// 64→64 @104×32 4.9 vs 5.3; 3×3 18→16 @416×128 6.9 vs 11.1; 3-D 3×3×3 64→32 @104×32×12 94
/// vs 134, 32→32 @52×16×6 6.0 vs 9.0; but 3×3 128→128 @52×16 9.7 vs 7.6, 3×3 256→256 @26×8
/// 8.7 vs 5.5, 3×3 1536→512 @13×4 73 vs 21.
///
/// AVX2 (bounds chosen, with rows of 8, from these measurements; `cargo bench --bench
/// direct_conv`, batch 4, 2 threads, best of 45 runs in three rounds, 2026-12-20, on the
/// 2-core AMD EPYC Zen 5 VM with a training job beside it, so rough; that CPU has AVX-512, so
/// im2col was timed with faer's GEMM kept to AVX2 by a local patch of its `avx512f` checks,
/// as on an AVX2-only CPU; direct vs im2col ms): stem 30.8 vs 36.6; 6→16 k7 s2 6.2 vs 9.1;
/// 16→32 k5 s2 @208×64 3.6 vs 4.9; 3×3 64→64 @104×32 9.4 vs 10.5; 3×3 18→16 @416×128 12.2
/// vs 15.9; 3-D 64→32 201 vs 242, 32→32 12.4 vs 13.9; even: 32→64 k3 s2 @104×32 1.43 vs
/// 1.50, 3×3 32→32 @13×4 (rows of 13) 0.08 vs 0.08, 3×3 64→64 @26×8 0.71 vs 0.68; and
/// 3×3 128→128 @52×16 7.9 vs 7.9, 3×3 256→256 @26×8 7.5 vs 6.5. NEON takes AVX-512's
/// bounds with rows of 4, not measured (no ARM machine).
pub fn suits_for(isa: Isa, g: &ConvGeom) -> bool {
    !g.is_pointwise()
        && (8..=64).contains(&g.c_out)
        && g.col_rows() <= 2048
        && g.output[2] >= isa.blocking().lanes
        && g.out_spatial() > 0
}

/// Padded-input layout: `(N, Cin, Dp, Hp, sw, Wq)` plus slack.
#[derive(Clone, Copy, Debug)]
struct Padded {
    dp: usize,
    hp: usize,
    wq: usize,
    sw: usize,
}

impl Padded {
    fn new(g: &ConvGeom) -> Self {
        let sw = g.stride[2];
        let wp = g.input[2] + 2 * g.padding[2];
        Padded {
            dp: g.input[0] + 2 * g.padding[0],
            hp: g.input[1] + 2 * g.padding[1],
            wq: wp.div_ceil(sw),
            sw,
        }
    }
    fn row_len(&self) -> usize {
        self.sw * self.wq
    }
    fn chan_len(&self) -> usize {
        self.dp * self.hp * self.row_len()
    }
}

/// Builds `xp` (see the module doc) for all images.
fn pad_input(x: &[f32], g: &ConvGeom, pd: Padded, parallel: bool) -> Box<[f32]> {
    let [di, hi, wi] = g.input;
    let [pz, py, px] = g.padding;
    let (chans, cl, rl) = (g.batch * g.c_in, pd.chan_len(), pd.row_len());
    let wp = wi + 2 * px;
    // Every element is written below (zero rows, rows with zero borders, slack), so the
    // buffer is not zeroed first: that memset was 4 % of the ResNet stem's time.
    let mut xp = Box::<[f32]>::new_uninit_slice(chans * cl + SLACK);
    let fill = |(nc, dst): (usize, &mut [MaybeUninit<f32>])| {
        let src = &x[nc * di * hi * wi..][..di * hi * wi];
        // one padded row, contiguous, then split into its sw phases
        let mut padded = vec![0.0f32; pd.wq * pd.sw];
        for (r, out) in dst.chunks_exact_mut(rl).enumerate() {
            let (z, yy) = (r / pd.hp, r % pd.hp);
            let inside = (pz..pz + di).contains(&z) && (py..py + hi).contains(&yy);
            if !inside {
                out.iter_mut().for_each(|o| {
                    o.write(0.0);
                });
                continue;
            }
            let row = &src[((z - pz) * hi + yy - py) * wi..][..wi];
            if pd.sw == 1 {
                let (left, rest) = out.split_at_mut(px);
                let (mid, right) = rest.split_at_mut(wi);
                left.iter_mut().chain(right).for_each(|o| {
                    o.write(0.0);
                });
                write_all(mid, row);
                continue;
            }
            padded[px..px + wi].copy_from_slice(row);
            match pd.sw {
                2 => {
                    let (even, odd) = out.split_at_mut(pd.wq);
                    for ((e, o), pair) in even.iter_mut().zip(odd).zip(padded.chunks_exact(2)) {
                        e.write(pair[0]);
                        o.write(pair[1]);
                    }
                }
                s => {
                    for (phase, dst) in out.chunks_exact_mut(pd.wq).enumerate() {
                        for (j, d) in dst.iter_mut().enumerate() {
                            d.write(padded[j * s + phase]);
                        }
                    }
                }
            }
        }
        debug_assert!(padded.len() >= wp);
    };
    let (body, slack) = xp.split_at_mut(chans * cl);
    slack.iter_mut().for_each(|o| {
        o.write(0.0);
    });
    if parallel {
        body.par_chunks_mut(cl).enumerate().for_each(fill);
    } else {
        body.chunks_mut(cl).enumerate().for_each(fill);
    }
    // SAFETY: every element was written: the slack above, and each channel's rows by `fill`
    // (rows outside the image as zeros, rows inside as all `sw·Wq` phase slots of `padded`).
    unsafe { xp.assume_init() }
}

fn write_all(dst: &mut [MaybeUninit<f32>], src: &[f32]) {
    for (d, &v) in dst.iter_mut().zip(src) {
        d.write(v);
    }
}

/// `channels` cut into the fewest blocks of at most `mr_max`, as even as possible (the first
/// ones one larger): `(c0, mr)` pairs. With `MR = 6` (AVX2), 16 channels run as 6 + 5 + 5
/// rather than 6 + 6 + 4, and 32 as 6 + 6 + 5 + 5 + 5 + 5 rather than 6 × 5 + 2: a block of
/// few channels has too few independent accumulators to hide the FMA latency.
fn channel_blocks(channels: usize, mr_max: usize) -> impl Iterator<Item = (usize, usize)> {
    let blocks = channels.div_ceil(mr_max);
    let (base, extra) = (channels / blocks.max(1), channels % blocks.max(1));
    (0..blocks).map(move |b| (b * base + b.min(extra), base + usize::from(b < extra)))
}

/// `w: (Cout, K)` → per block `(o0, mr)` of [`channel_blocks`], a `K × mr` row-major panel
/// at `o0·K`.
fn pack_weights(w: &[f32], c_out: usize, k: usize, mr_max: usize) -> Vec<f32> {
    let mut wp = vec![0.0f32; c_out * k];
    for (o0, mr) in channel_blocks(c_out, mr_max) {
        let panel = &mut wp[o0 * k..][..mr * k];
        for m in 0..mr {
            let row = &w[(o0 + m) * k..][..k];
            for (kk, &v) in row.iter().enumerate() {
                panel[kk * mr + m] = v;
            }
        }
    }
    wp
}

/// Panics unless `g` is a geometry the kernels may trust (each output size at most its
/// formula's, so every tap of every output lies in the padded input) and the slices have its
/// lengths. The `*_with` entry points are public and safe; the kernels behind them are not.
fn check_call(what: &str, isa: Isa, g: &ConvGeom, lens: &[(&str, usize, usize)]) {
    assert!(isa.is_supported(), "{what}: this CPU cannot run {isa:?}");
    for a in 0..3 {
        let full = conv_out_size(
            g.input[a],
            g.kernel[a],
            g.stride[a],
            g.padding[a],
            g.dilation[a],
        );
        assert!(
            full.is_some_and(|f| g.output[a] <= f) || g.output[a] == 0,
            "{what}: output size {:?} does not fit geometry {g:?}",
            g.output
        );
    }
    check_lens(what, g, lens);
}

/// `y = (accumulate ? y : 0) + bias + conv(x, w)` for `f32` with the direct kernel of `isa`,
/// whatever the geometry (also where [`suits_for`] would say im2col is faster). Shapes as
/// [`super::conv::conv_forward`]; `parallel` spreads the output rows over the rayon pool.
///
/// # Panics
/// If the CPU cannot run `isa` ([`Isa::is_supported`]), or the lengths or the geometry are
/// inconsistent.
pub fn conv_forward_with(
    isa: Isa,
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    y: &mut [f32],
    g: &ConvGeom,
    accumulate: bool,
    parallel: bool,
) {
    check_call(
        "conv_forward_with",
        isa,
        g,
        &[
            ("x", x.len(), g.x_len()),
            ("w", w.len(), g.w_len()),
            ("y", y.len(), g.y_len()),
            ("bias", bias.map_or(g.c_out, <[f32]>::len), g.c_out),
        ],
    );
    forward(isa, x, w, bias, y, g, accumulate, parallel);
}

/// [`conv_forward_with`] with [`selected_isa`]. The caller ([`super::conv`]) has checked the
/// lengths and that [`available`] holds.
pub(crate) fn conv_forward_direct(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    y: &mut [f32],
    g: &ConvGeom,
    accumulate: bool,
    parallel: bool,
) {
    let isa = selected_isa().expect("conv_forward_direct: no SIMD instruction set");
    forward(isa, x, w, bias, y, g, accumulate, parallel);
}

/// The forward; `isa` is supported and the lengths and geometry are checked.
fn forward(
    isa: Isa,
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    y: &mut [f32],
    g: &ConvGeom,
    accumulate: bool,
    parallel: bool,
) {
    if g.y_len() == 0 {
        return;
    }
    let pd = Padded::new(g);
    let xp = pad_input(x, g, pd, parallel);
    let k = g.col_rows();
    let wp = pack_weights(w, g.c_out, k, isa.blocking().mr);
    let [_, ho, wo] = g.output;
    let po = g.out_spatial();
    let [kd, kh, kw] = g.kernel;
    let [sd, sh, sw] = g.stride;
    let [dd, dh, dw] = g.dilation;
    // width taps: offset of (phase, column) inside a padded row
    let taps: Vec<usize> = (0..kw)
        .map(|e| (e * dw % sw) * pd.wq + e * dw / sw)
        .collect();
    let out_rows = g.batch * g.output[0] * ho;
    let y_ptr = SharedPtr(y.as_mut_ptr());
    let task = |rows: &mut Vec<usize>, t: usize| {
        let (n, od, oh) = (t / (g.output[0] * ho), (t / ho) % g.output[0], t % ho);
        // start of each (c, a, b) input row inside image n's padded input
        rows.clear();
        for c in 0..g.c_in {
            for a in 0..kd {
                for b in 0..kh {
                    rows.push(
                        ((c * pd.dp + od * sd + a * dd) * pd.hp + oh * sh + b * dh) * pd.row_len(),
                    );
                }
            }
        }
        let x_n = &xp[n * g.c_in * pd.chan_len()..];
        let row = Row {
            x: x_n,
            rows,
            taps: &taps,
            w: &wp,
            k,
            channels: g.c_out,
            width: wo,
            y: y_ptr,
            y_base: n * g.c_out * po + (od * ho + oh) * wo,
            y_stride: po,
            bias,
            accumulate,
        };
        // SAFETY: the CPU has `isa` (the callers check); `row` obeys `Row`'s contract: the
        // padding and slack of `xp` cover every read, and this task writes only output row
        // (n, od, oh).
        unsafe { run_row(isa, &row) };
    };
    let offsets = || Vec::with_capacity(g.c_in * kd * kh);
    if parallel {
        (0..out_rows)
            .into_par_iter()
            .for_each_init(offsets, |rows, t| task(rows, t));
    } else {
        let mut rows = offsets();
        (0..out_rows).for_each(|t| task(&mut rows, t));
    }
}

/// The output row cut into blocks `(ow0, nv)` of `nv ≤ nv_max` vectors of `lanes` floats: as
/// many full `nv_max`-vector blocks as fit, and the rest in one block; a rest of one vector
/// after full blocks (with `nv_max ≥ 3`) is merged with the block before it into two of about
/// half (`3 + 1` → `2 + 2`: a single-vector block keeps the FMA units half busy).
fn width_blocks(wo: usize, lanes: usize, nv_max: usize) -> Vec<(usize, usize)> {
    let nvec = wo.div_ceil(lanes);
    let mut sizes = vec![nv_max; nvec / nv_max];
    match nvec % nv_max {
        0 => {}
        1 if nv_max >= 3 && !sizes.is_empty() => {
            sizes.pop();
            let n = nv_max + 1;
            sizes.extend([n - n / 2, n / 2]);
        }
        r => sizes.push(r),
    }
    let mut ow0 = 0;
    sizes
        .into_iter()
        .map(|nv| {
            let b = (ow0, nv);
            ow0 += lanes * nv;
            b
        })
        .collect()
}

/// One output row of a direct convolution: all `channels` (in [`channel_blocks`] of `MR`) ×
/// `width` positions (in [`width_blocks`]), output channel `c` at `y + y_base + c·y_stride`.
struct Row<'a> {
    /// The padded input of this image, from its first element.
    x: &'a [f32],
    rows: &'a [usize],
    taps: &'a [usize],
    /// Packed weights (see [`pack_weights`], `channel_blocks` of `S::MR`): block `c0` at `c0·k`,
    /// `k × mr`.
    w: &'a [f32],
    k: usize,
    channels: usize,
    width: usize,
    y: SharedPtr<f32>,
    y_base: usize,
    y_stride: usize,
    bias: Option<&'a [f32]>,
    accumulate: bool,
}

impl Row<'_> {
    /// # Safety
    /// The CPU has `S::ISA`; `w` is packed in `channel_blocks(channels, S::MR)`; every
    /// `rows[i] + taps[j] + width + LANES − 1` lies in `x`; the output row
    /// `y + y_base + c·y_stride + [0, width)` is in bounds and written by no other task.
    unsafe fn run<S: Simd>(&self) {
        let (lanes, mr_max) = (S::LANES, S::MR);
        for (j0, nv) in width_blocks(self.width, lanes, S::NV) {
            // lanes of the block's last vector inside the row, 1..=lanes
            let tail = (self.width - j0).min(lanes * nv) - lanes * (nv - 1);
            for (c0, mr) in channel_blocks(self.channels, mr_max) {
                let mut init = [0.0f32; MAX_MR];
                if let Some(b) = self.bias {
                    init[..mr].copy_from_slice(&b[c0..c0 + mr]);
                }
                let job = Block {
                    x: self.x[j0..].as_ptr(),
                    x_len: self.x.len() - j0,
                    rows: self.rows,
                    taps: self.taps,
                    w: self.w[c0 * self.k..][..mr * self.k].as_ptr(),
                    init,
                    // SAFETY: in bounds by this function's contract.
                    y: unsafe { self.y.get().add(self.y_base + c0 * self.y_stride + j0) },
                    y_stride: self.y_stride,
                    tail,
                    accumulate: self.accumulate,
                };
                // SAFETY: the caller's contract is `Block`'s.
                unsafe { dispatch::<S>(mr, nv, &job) };
            }
        }
    }
}

/// One register block's inputs. Memory contract, with `L` the lanes of the instruction set
/// and `nv` the block's vectors: for every row offset `r` and tap `t`,
/// `x[r + t .. r + t + L·nv]` lies in the first `x_len` floats; `w` holds `K × mr` floats;
/// `y + m·y_stride + [0, L·(nv − 1) + tail)` is writable for `m < mr`.
struct Block<'a> {
    x: *const f32,
    x_len: usize,
    rows: &'a [usize],
    taps: &'a [usize],
    w: *const f32,
    init: [f32; MAX_MR],
    y: *mut f32,
    y_stride: usize,
    /// Lanes of the last vector inside the row, `1..=L`.
    tail: usize,
    accumulate: bool,
}

/// Runs the kernel of `S` instantiated for `mr` channels and `nv` vectors (only the
/// `mr ≤ S::MR`, `nv ≤ S::NV` instances are built).
///
/// # Safety
/// The CPU has `S::ISA` and `job` obeys [`Block`]'s contract for `nv`.
unsafe fn dispatch<S: Simd>(mr: usize, nv: usize, job: &Block) {
    debug_assert!(
        job.rows.iter().max().copied().unwrap_or(0)
            + job.taps.iter().max().copied().unwrap_or(0)
            + S::LANES * nv
            <= job.x_len
    );
    debug_assert!((1..=S::LANES).contains(&job.tail));
    macro_rules! go {
        ($(($m:literal, $v:literal)),*) => {
            $(
                if const { $m <= S::MR && $v <= S::NV } && mr == $m && nv == $v {
                    // SAFETY: the caller's contract; `M ≤ MR`, `V ≤ NV` by the test above.
                    return unsafe { S::block::<$m, $v>(job) };
                }
            )*
        };
    }
    go!(
        (1, 1),
        (1, 2),
        (1, 3),
        (2, 1),
        (2, 2),
        (2, 3),
        (3, 1),
        (3, 2),
        (3, 3),
        (4, 1),
        (4, 2),
        (4, 3),
        (5, 1),
        (5, 2),
        (5, 3),
        (6, 1),
        (6, 2),
        (6, 3),
        (7, 1),
        (7, 2),
        (7, 3),
        (8, 1),
        (8, 2),
        (8, 3)
    );
    unreachable!("direct conv block {mr}×{nv} on {:?}", S::ISA)
}

/// The micro-kernel, once for every instruction set: `M` output channels × `V` vectors of
/// `S::LANES` outputs, accumulated in registers over all `(row, tap)` pairs, then stored
/// (added to `y` when accumulating), the last vector through its first `tail` lanes only.
/// Always inlined into `S::block`'s `#[target_feature]` entry.
///
/// # Safety
/// As [`Simd::block`].
#[inline(always)]
unsafe fn kernel<S: Simd, const M: usize, const V: usize>(job: &Block) {
    let lanes = S::LANES;
    // SAFETY: the caller guarantees the CPU has `S::ISA` and `Block`'s memory contract.
    unsafe {
        let mut acc = [[S::splat(0.0); V]; M];
        for (m, row) in acc.iter_mut().enumerate() {
            let b = S::splat(job.init[m]);
            for a in row.iter_mut() {
                *a = b;
            }
        }
        let mut wk = job.w;
        for &r in job.rows {
            let xr = job.x.add(r);
            for &t in job.taps {
                let xt = xr.add(t);
                let mut xv = [S::splat(0.0); V];
                for (v, xv) in xv.iter_mut().enumerate() {
                    *xv = S::load(xt.add(lanes * v));
                }
                for (m, row) in acc.iter_mut().enumerate() {
                    let wv = S::splat(*wk.add(m));
                    for (a, &xv) in row.iter_mut().zip(&xv) {
                        *a = S::fma(wv, xv, *a);
                    }
                }
                wk = wk.add(M);
            }
        }
        for (m, row) in acc.iter().enumerate() {
            let yr = job.y.add(m * job.y_stride);
            for (v, &a) in row.iter().enumerate() {
                let p = yr.add(lanes * v);
                if v + 1 == V && job.tail < lanes {
                    let a = if job.accumulate {
                        S::add(a, S::load_first(p, job.tail))
                    } else {
                        a
                    };
                    S::store_first(p, a, job.tail);
                } else {
                    let a = if job.accumulate {
                        S::add(a, S::load(p))
                    } else {
                        a
                    };
                    S::store(p, a);
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// strided input gradient (and so the transposed convolution) by stride phases

/// The taps of one axis that reach input positions `i ≡ r (mod s)`: for `i = s·j + r`, the
/// output `o = j + off` with `off = (r + p − t·d)/s` for every tap `t` whose `r + p − t·d` is a
/// multiple of `s`. Returns `(t, off)` pairs.
fn phase_taps(r: usize, s: usize, p: usize, d: usize, k: usize) -> Vec<(usize, isize)> {
    (0..k)
        .filter_map(|t| {
            let v = (r + p) as isize - (t * d) as isize;
            (v.rem_euclid(s as isize) == 0).then_some((t, v.div_euclid(s as isize)))
        })
        .collect()
}

/// One axis of the phase decomposition: per residue `r < s`, its taps and the number
/// `J_r = ⌈(I − r)/s⌉` of input positions in it.
struct AxisPhases {
    s: usize,
    taps: Vec<Vec<(usize, isize)>>,
    len: Vec<usize>,
}

impl AxisPhases {
    fn new(g: &ConvGeom, a: usize) -> Self {
        let (s, p, d, k, i) = (
            g.stride[a],
            g.padding[a],
            g.dilation[a],
            g.kernel[a],
            g.input[a],
        );
        AxisPhases {
            s,
            taps: (0..s).map(|r| phase_taps(r, s, p, d, k)).collect(),
            len: (0..s)
                .map(|r| if r < i { (i - r).div_ceil(s) } else { 0 })
                .collect(),
        }
    }
    /// Zero padding of `dy` along this axis so that `o = j + off` is always in the buffer.
    fn pad(&self, out: usize) -> usize {
        let mut pad = 0isize;
        for (taps, &len) in self.taps.iter().zip(&self.len) {
            for &(_, off) in taps {
                if len > 0 {
                    pad = pad
                        .max(-off)
                        .max(len as isize - 1 + off - (out as isize - 1));
                }
            }
        }
        pad.max(0) as usize
    }
}

/// Whether the direct strided input gradient takes this geometry, with the instruction set
/// the direct path uses ([`selected_isa`]; without one, `Scalar`'s lane count). See
/// [`suits_input_grad_for`].
pub fn suits_input_grad(g: &ConvGeom) -> bool {
    suits_input_grad_for(selected_isa().unwrap_or(Isa::Scalar), g)
}

/// Whether the strided input gradient by stride phases suits this geometry on `isa`: a
/// stride above 1 on some axis, 8–64 input channels (AVX2: 8–32; the register block runs
/// over them), at most 2048 taps per phase, and phase rows of at least one full vector
/// (`lanes` positions).
///
/// AVX2's 32 is chosen from these measurements (as in [`suits_for`]: 2026-12-20, the shared
/// Zen 5 VM, im2col's GEMM kept to AVX2; direct vs col2im ms): input gradient of 16→32 k5 s2
/// @208×64 3.75 vs 7.50, of 32→64 k3 s2 @104×32 1.66 vs 1.95, 3-D transposed conv 32→16 k3
/// s2 @26×8×6 2.18 vs 2.91; but of 64→128 k3 s2 @52×16 1.66 vs 1.45. (AVX-512 on the same
/// machine, with faer's AVX-512 GEMM: 2.37 vs 6.18, 1.04 vs 1.43, 1.44 vs 2.31, 0.99 vs
/// 1.00.)
pub fn suits_input_grad_for(isa: Isa, g: &ConvGeom) -> bool {
    let c_in_max = if isa == Isa::Avx2 { 32 } else { 64 };
    if g.stride == [1, 1, 1]
        || !(8..=c_in_max).contains(&g.c_in)
        || g.x_len() == 0
        || g.y_len() == 0
    {
        return false;
    }
    let taps_max: usize = (0..3)
        .map(|a| g.kernel[a].div_ceil(g.stride[a]).max(1))
        .product();
    g.c_out * taps_max <= 2048 && g.input[2] / g.stride[2] >= isa.blocking().lanes
}

/// `dx = (accumulate ? dx : 0) + convᵀ(dy)` with the direct kernel of `isa`, the way
/// [`super::conv::conv_backward_input`] runs it: a stride-1 convolution (not 1×1) through the
/// flipped-kernel rewrite (a direct forward of `dy`), any other by stride phases
/// (`input_grad_by_phases`); whatever the geometry. Shapes as
/// [`super::conv::conv_backward_input`].
///
/// # Panics
/// If the CPU cannot run `isa` ([`Isa::is_supported`]), or the lengths or the geometry are
/// inconsistent.
pub fn conv_input_grad_with(
    isa: Isa,
    dy: &[f32],
    w: &[f32],
    dx: &mut [f32],
    g: &ConvGeom,
    accumulate: bool,
    parallel: bool,
) {
    check_call(
        "conv_input_grad_with",
        isa,
        g,
        &[
            ("dy", dy.len(), g.y_len()),
            ("w", w.len(), g.w_len()),
            ("dx", dx.len(), g.x_len()),
        ],
    );
    if let Some(flipped) = flipped_geometry(g) {
        let wt = flip_transpose_kernel(w, g);
        forward(isa, dy, &wt, None, dx, &flipped, accumulate, parallel);
    } else {
        input_grad_by_phases(isa, dy, w, dx, g, accumulate, parallel);
    }
}

/// [`input_grad_by_phases`] with [`selected_isa`]. The caller ([`super::conv`]) has checked
/// the lengths and that [`available`] holds.
pub(crate) fn conv_input_grad_direct(
    dy: &[f32],
    w: &[f32],
    dx: &mut [f32],
    g: &ConvGeom,
    accumulate: bool,
    parallel: bool,
) {
    let isa = selected_isa().expect("conv_input_grad_direct: no SIMD instruction set");
    input_grad_by_phases(isa, dy, w, dx, g, accumulate, parallel);
}

/// `dx = (accumulate ? dx : 0) + convᵀ(dy)` for a strided convolution, without col2im:
/// input positions split into `sD·sH·sW` phases (`i ≡ r mod s` per axis); each phase is a
/// stride-1 correlation of `dy` with the taps that reach it,
/// `dx[n, c, s·j + r] = Σ_{o, t ∈ T_r} w[o, c, t] · dy[n, o, j + off_t]`,
/// run by the same register-blocked kernel as the forward (blocks over input channels `c`).
/// Tasks are rows `(n, d, h)` of `dx`: the D and H phases pick the taps, the `sW` W phases of
/// the row are computed into a per-thread scratch and interleaved straight into the row
/// (measured on the stereo network's 3-D transposed conv 32→16 at 6×8×26: 7.1 ms with one
/// pass per phase over a phase-major buffer and then over `dx`, 2.1 ms this way; AVX-512).
/// Shapes as [`super::conv::conv_backward_input`]; `isa` is supported and the lengths and
/// geometry are checked.
fn input_grad_by_phases(
    isa: Isa,
    dy: &[f32],
    w: &[f32],
    dx: &mut [f32],
    g: &ConvGeom,
    accumulate: bool,
    parallel: bool,
) {
    if g.x_len() == 0 {
        return;
    }
    if g.y_len() == 0 {
        if !accumulate {
            dx.fill(0.0);
        }
        return;
    }
    let mr_max = isa.blocking().mr;
    let axes = [
        AxisPhases::new(g, 0),
        AxisPhases::new(g, 1),
        AxisPhases::new(g, 2),
    ];
    let pads = [
        axes[0].pad(g.output[0]),
        axes[1].pad(g.output[1]),
        axes[2].pad(g.output[2]),
    ];
    // dy with that padding, as a stride-1 "input" (the Padded layout with sw = 1)
    let dy_geom = ConvGeom {
        batch: g.batch,
        c_in: g.c_out,
        c_out: g.c_in,
        input: g.output,
        kernel: [1, 1, 1],
        stride: [1, 1, 1],
        padding: pads,
        dilation: [1, 1, 1],
        output: g.output,
    };
    let pd = Padded::new(&dy_geom);
    let dyp = pad_input(dy, &dy_geom, pd, parallel);
    let [di, hi, wi] = g.input;
    let (cin, cout) = (g.c_in, g.c_out);
    let (sd, sh, sw) = (axes[0].s, axes[1].s, axes[2].s);
    // per (rd, rh, rw) phase with taps on every axis: its packed weights (rows (o, ud, uh, uw),
    // channel_blocks of `mr_max` input channels) and reduction length
    let phase_index = |rd: usize, rh: usize, rw: usize| (rd * sh + rh) * sw + rw;
    let mut packed: Vec<Option<(Vec<f32>, usize)>> = Vec::with_capacity(sd * sh * sw);
    for rd in 0..sd {
        for rh in 0..sh {
            for rw in 0..sw {
                let (td, th, tw) = (&axes[0].taps[rd], &axes[1].taps[rh], &axes[2].taps[rw]);
                if td.is_empty() || th.is_empty() || tw.is_empty() {
                    packed.push(None);
                    continue;
                }
                let k = cout * td.len() * th.len() * tw.len();
                let mut wp = vec![0.0f32; cin * k];
                for (c0, mr) in channel_blocks(cin, mr_max) {
                    let panel = &mut wp[c0 * k..][..mr * k];
                    let mut row = 0;
                    for o in 0..cout {
                        for &(a, _) in td {
                            for &(b, _) in th {
                                for &(e, _) in tw {
                                    for m in 0..mr {
                                        let wi_ = (((o * cin + c0 + m) * g.kernel[0] + a)
                                            * g.kernel[1]
                                            + b)
                                            * g.kernel[2]
                                            + e;
                                        panel[row * mr + m] = w[wi_];
                                    }
                                    row += 1;
                                }
                            }
                        }
                    }
                }
                packed.push(Some((wp, k)));
            }
        }
    }
    // width taps of each W phase, as offsets into a padded dy row
    let taps_w: Vec<Vec<usize>> = axes[2]
        .taps
        .iter()
        .map(|tw| {
            tw.iter()
                .map(|&(_, off)| (off + pads[2] as isize) as usize)
                .collect()
        })
        .collect();
    let jw_max = axes[2].len.iter().max().copied().unwrap_or(0);
    let dx_ptr = SharedPtr(dx.as_mut_ptr());
    // One task per dx row (n, d, h), all channels: each W phase of the row is computed into
    // `buf` (sw × Cin × J_w, in L1) and interleaved straight into dx — no phase-sized
    // intermediate, no second pass over dx.
    let task = |(buf, rows): &mut (Vec<f32>, Vec<usize>), t: usize| {
        let (n, d, h) = (t / (di * hi), (t / hi) % di, t % hi);
        let (rd, jd, rh, jh) = (d % sd, d / sd, h % sh, h / sh);
        let (td, th) = (&axes[0].taps[rd], &axes[1].taps[rh]);
        // the W phases of this row that have taps and positions
        let phase = |rw: usize| {
            packed[phase_index(rd, rh, rw)]
                .as_ref()
                .filter(|_| axes[2].len[rw] > 0)
        };
        rows.clear();
        for o in 0..cout {
            for &(_, od) in td {
                for &(_, oh) in th {
                    let zd = (jd as isize + od + pads[0] as isize) as usize;
                    let zh = (jh as isize + oh + pads[1] as isize) as usize;
                    rows.push(((o * pd.dp + zd) * pd.hp + zh) * pd.row_len());
                }
            }
        }
        let buf_ptr = SharedPtr(buf.as_mut_ptr());
        for (rw, taps) in taps_w.iter().enumerate() {
            let Some((wp, k)) = phase(rw) else {
                continue;
            };
            let row = Row {
                x: &dyp[n * cout * pd.chan_len()..],
                rows,
                taps,
                w: wp,
                k: *k,
                channels: cin,
                width: axes[2].len[rw],
                y: buf_ptr,
                y_base: rw * cin * jw_max,
                y_stride: jw_max,
                bias: None,
                accumulate: false,
            };
            // SAFETY: the CPU has `isa` (the callers check); the padding of `dyp` covers every
            // read; `buf` holds sw·Cin·J_w floats and this W phase writes its own Cin × len
            // block of it.
            unsafe { run_row(isa, &row) };
        }
        for c in 0..cin {
            let base = (((n * cin + c) * di + d) * hi + h) * wi;
            // SAFETY: dx row (n, c, d, h) is in bounds and owned by this task alone.
            let dst = unsafe { std::slice::from_raw_parts_mut(dx_ptr.get().add(base), wi) };
            for rw in 0..sw.min(wi) {
                let lane = dst[rw..].iter_mut().step_by(sw);
                if phase(rw).is_some() {
                    let src = &buf[(rw * cin + c) * jw_max..][..axes[2].len[rw]];
                    if accumulate {
                        lane.zip(src).for_each(|(o, &v)| *o += v);
                    } else {
                        lane.zip(src).for_each(|(o, &v)| *o = v);
                    }
                } else if !accumulate {
                    lane.for_each(|o| *o = 0.0);
                }
            }
        }
    };
    let rows_total = g.batch * di * hi;
    // per worker: the row's W phases, and the input-row offsets of its taps
    let scratch = || (vec![0.0f32; sw * cin * jw_max], Vec::new());
    if parallel {
        (0..rows_total)
            .into_par_iter()
            .for_each_init(scratch, |state, t| task(state, t));
    } else {
        let mut state = scratch();
        (0..rows_total).for_each(|t| task(&mut state, t));
    }
}

// ---------------------------------------------------------------------------------------------
// weight gradient: a reduction over output positions

/// Whether the direct weight gradient is the faster choice for this geometry, with the
/// instruction set the direct path uses ([`selected_isa`]; without one, `Scalar`'s lane
/// count, though then [`available`] is false). See [`suits_weight_grad_for`].
pub fn suits_weight_grad(g: &ConvGeom) -> bool {
    suits_weight_grad_for(selected_isa().unwrap_or(Isa::Scalar), g)
}

/// Whether the direct weight gradient ([`conv_weight_grad_with`]) is the faster choice for
/// this geometry on `isa`. Measured (`DIRECT_BENCH_ONLY=dW cargo bench --bench direct_conv`,
/// 2 threads, batch 4, AMD EPYC Zen 5, 2026-12-21): im2col + faer's GEMM was faster on every
/// shape with 16–64 output channels (the stereo refinement's 3×3 16→16 at 208×64: 1.68 ms
/// against 2.28 on AVX-512 and 1.71 on AVX2; 3×3 64→64 at 104×32: 3.77 against 8.52 / 5.95 —
/// the compiled AVX-512 block keeps its accumulators on the stack), and slower only where
/// the GEMM degenerates to one row: the refinement's 3×3 16→1 head at 416×128, 3.05 ms against
/// 1.46 (AVX-512) and 1.91 (AVX2). So, until the kernel's blocks stay in registers:
/// - a single output channel (`Cout = 1`);
/// - not a 1×1 stride-1 convolution (its column matrix is the input itself);
/// - `K = Cin·kD·kH·kW ≤ 1024`;
/// - rows of at least one full vector (`lanes` outputs) and at least 1024 output positions
///   per image.
pub fn suits_weight_grad_for(isa: Isa, g: &ConvGeom) -> bool {
    !g.is_pointwise()
        && g.c_out == 1
        && g.col_rows() <= 1024
        && g.output[2] >= isa.grad_blocking().lanes
        && g.out_spatial() >= 1024
}

/// `dw = (accumulate ? dw : 0) + Σ_n Σ_q dy[n, o, q] · xp[n, c, q·s + (a, b, e)·d]` for
/// `f32` with the direct kernel of `isa` (`xp`: the input with its zero padding explicit),
/// whatever the geometry (also where [`suits_weight_grad_for`] would say im2col is faster).
/// Shapes as [`super::conv::conv_backward_weight`]: `x: (N, Cin, D, H, W)`,
/// `dy: (N, Cout, Do, Ho, Wo)`, `dw: (Cout, Cin, kD, kH, kW)`; `parallel` spreads the tasks
/// over the rayon pool. The result does not depend on `parallel` or on the pool's size
/// (bit for bit); it depends on the lane count of `isa` (the order of the sums).
///
/// # Panics
/// If the CPU cannot run `isa` ([`Isa::is_supported`]), or the lengths or the geometry are
/// inconsistent.
pub fn conv_weight_grad_with(
    isa: Isa,
    x: &[f32],
    dy: &[f32],
    dw: &mut [f32],
    g: &ConvGeom,
    accumulate: bool,
    parallel: bool,
) {
    check_call(
        "conv_weight_grad_with",
        isa,
        g,
        &[
            ("x", x.len(), g.x_len()),
            ("dy", dy.len(), g.y_len()),
            ("dw", dw.len(), g.w_len()),
        ],
    );
    weight_grad(isa, x, dy, dw, g, accumulate, parallel);
}

/// [`conv_weight_grad_with`] with [`selected_isa`]. The caller ([`super::conv`]) has checked
/// the lengths and that [`available`] holds.
pub(crate) fn conv_weight_grad_direct(
    x: &[f32],
    dy: &[f32],
    dw: &mut [f32],
    g: &ConvGeom,
    accumulate: bool,
    parallel: bool,
) {
    let isa = selected_isa().expect("conv_weight_grad_direct: no SIMD instruction set");
    weight_grad(isa, x, dy, dw, g, accumulate, parallel);
}

/// Output positions per chunk of the weight gradient (a chunk is whole output rows; the
/// last one may be shorter): one task's `dy` rows and input rows stay in L2 across its
/// register blocks, and the lane sums at the end of each block are ~2 % of its FMAs.
const GRAD_CHUNK_POSITIONS: usize = 4096;

/// At most this many floats of per-chunk partial sums (`chunks × Cout·K`); past it the
/// chunks grow.
const GRAD_PARTIALS_MAX: usize = 1 << 22;

/// The weight gradient; `isa` is supported and the lengths and geometry are checked.
///
/// The `N·Do·Ho` output rows are cut into chunks of whole rows (about
/// [`GRAD_CHUNK_POSITIONS`] positions, from the geometry alone); a task is a (chunk, block of
/// `mr` output channels) pair and computes that block's rows of the chunk's partial `dW`,
/// one register block of `mr × nk` (output channel, `K` column) sums at a time, each summed
/// over all the chunk's positions in vector lanes and then across its lanes. `dW` is then
/// `(accumulate ? dW : 0) + Σ_chunks partial`, in chunk order: the same sums in the same
/// order whatever the thread count or timing.
fn weight_grad(
    isa: Isa,
    x: &[f32],
    dy: &[f32],
    dw: &mut [f32],
    g: &ConvGeom,
    accumulate: bool,
    parallel: bool,
) {
    let wl = g.w_len();
    if wl == 0 {
        return;
    }
    if g.y_len() == 0 {
        if !accumulate {
            dw.fill(0.0);
        }
        return;
    }
    let pd = Padded::new(g);
    let xp = pad_input(x, g, pd, parallel);
    let bl = isa.grad_blocking();
    let (k, rl) = (g.col_rows(), pd.row_len());
    let [od_n, ho, wo] = g.output;
    let po = g.out_spatial();
    let [kd, kh, kw] = g.kernel;
    let [sd, sh, sw] = g.stride;
    let [dd, dh, dw_] = g.dilation;
    // per K column (c, a, b, e): its offset in xp for the output row (n, od, oh) = (0, 0, 0)
    let mut cols = Vec::with_capacity(k);
    for c in 0..g.c_in {
        for a in 0..kd {
            for b in 0..kh {
                for e in 0..kw {
                    let tap = (e * dw_ % sw) * pd.wq + e * dw_ / sw;
                    cols.push(((c * pd.dp + a * dd) * pd.hp + b * dh) * rl + tap);
                }
            }
        }
    }
    // per output row (n, od, oh): its shift in xp and its start in dy (channel 0)
    let rows: Vec<(usize, usize)> = (0..g.batch * od_n * ho)
        .map(|t| {
            let (n, od, oh) = (t / (od_n * ho), (t / ho) % od_n, t % ho);
            (
                n * g.c_in * pd.chan_len() + (od * sd * pd.hp + oh * sh) * rl,
                n * g.c_out * po + (od * ho + oh) * wo,
            )
        })
        .collect();
    let mut per_chunk = GRAD_CHUNK_POSITIONS.div_ceil(wo).max(1);
    while rows.len().div_ceil(per_chunk) * wl > GRAD_PARTIALS_MAX {
        per_chunk *= 2;
    }
    let chunks = rows.len().div_ceil(per_chunk);
    let co_blocks: Vec<(usize, usize)> = channel_blocks(g.c_out, bl.mr).collect();
    let k_blocks: Vec<(usize, usize)> = channel_blocks(k, bl.nk).collect();
    let mut partials = vec![0.0f32; chunks * wl];
    let part_ptr = SharedPtr(partials.as_mut_ptr());
    let task = |t: usize| {
        let (chunk, (o0, mr)) = (t / co_blocks.len(), co_blocks[t % co_blocks.len()]);
        let rows = &rows[chunk * per_chunk..((chunk + 1) * per_chunk).min(rows.len())];
        for &(k0, nk) in &k_blocks {
            let mut offs = [0usize; MAX_GNK];
            offs[..nk].copy_from_slice(&cols[k0..k0 + nk]);
            let job = GradBlock {
                x: xp.as_ptr(),
                x_len: xp.len(),
                cols: offs,
                dy: dy[o0 * po..].as_ptr(),
                dy_len: dy.len() - o0 * po,
                dy_stride: po,
                rows,
                width: wo,
                // SAFETY: in bounds of `partials` (chunk < chunks, o0 + mr ≤ Cout, k0 + nk ≤ K).
                out: unsafe { part_ptr.get().add(chunk * wl + o0 * k + k0) },
                out_stride: k,
            };
            // SAFETY: the CPU has `isa` (the callers check); the padding of `xp` covers every
            // read (each output's taps lie in the padded input, `check_call`); `dy` rows are
            // whole rows of the checked `dy`; this task alone writes rows o0..o0 + mr of its
            // chunk's partial.
            unsafe { run_grad_block(isa, mr, nk, &job) };
        }
    };
    let tasks = chunks * co_blocks.len();
    if parallel {
        (0..tasks).into_par_iter().for_each(task);
    } else {
        (0..tasks).for_each(task);
    }
    let sum = |(i, d): (usize, &mut f32)| {
        let mut s = if accumulate { *d } else { 0.0 };
        for c in 0..chunks {
            s += partials[c * wl + i];
        }
        *d = s;
    };
    if parallel && chunks * wl >= 1 << 16 {
        dw.par_iter_mut().enumerate().for_each(sum);
    } else {
        dw.iter_mut().enumerate().for_each(sum);
    }
}

/// One register block of the weight gradient. Memory contract, with `L` the lanes of the
/// instruction set: for every row `(xs, ys)` and column `j < N`, the `width` floats at
/// `x + xs + cols[j]` lie in the first `x_len` floats, and for `m < M` those at
/// `dy + ys + m·dy_stride` in the first `dy_len`; `out + m·out_stride + j` is writable.
struct GradBlock<'a> {
    x: *const f32,
    x_len: usize,
    /// Offsets in `x` of the block's `K` columns (the first `N` used).
    cols: [usize; MAX_GNK],
    /// `dy` at the block's first output channel.
    dy: *const f32,
    dy_len: usize,
    /// Floats between output channels in `dy` (`P`).
    dy_stride: usize,
    /// Per output row: its shift in `x` and its start in `dy`.
    rows: &'a [(usize, usize)],
    /// Output positions per row (`Wo`).
    width: usize,
    out: *mut f32,
    out_stride: usize,
}

/// Runs the weight-gradient kernel of `isa` for an `mr × nk` block.
///
/// # Safety
/// The CPU has `isa`, `mr ≤ GMR`, `nk ≤ GNK` of `isa`, and `job` obeys [`GradBlock`]'s
/// contract.
unsafe fn run_grad_block(isa: Isa, mr: usize, nk: usize, job: &GradBlock) {
    // SAFETY: the caller's contract.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => grad_dispatch::<x86::Avx512>(mr, nk, job),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => grad_dispatch::<x86::Avx2>(mr, nk, job),
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => grad_dispatch::<arm::Neon>(mr, nk, job),
            Isa::Scalar => grad_dispatch::<Scalar>(mr, nk, job),
            other => unreachable!("direct weight gradient: {other:?} is not built for this target"),
        }
    }
}

/// Runs the weight-gradient kernel of `S` instantiated for `mr` output channels and `nk`
/// columns (only the `mr ≤ S::GMR`, `nk ≤ S::GNK` instances are built).
///
/// # Safety
/// The CPU has `S::ISA` and `job` obeys [`GradBlock`]'s contract.
unsafe fn grad_dispatch<S: Simd>(mr: usize, nk: usize, job: &GradBlock) {
    debug_assert!(job.rows.iter().all(|&(xs, ys)| {
        job.cols[..nk]
            .iter()
            .all(|&c| xs + c + job.width <= job.x_len)
            && ys + (mr - 1) * job.dy_stride + job.width <= job.dy_len
    }));
    macro_rules! go {
        ($(($m:literal, $n:literal)),*) => {
            $(
                if const { $m <= S::GMR && $n <= S::GNK } && mr == $m && nk == $n {
                    // SAFETY: the caller's contract; `M ≤ GMR`, `N ≤ GNK` by the test above.
                    return unsafe { S::grad_block::<$m, $n>(job) };
                }
            )*
        };
    }
    go!(
        (1, 1),
        (1, 2),
        (1, 3),
        (1, 4),
        (1, 5),
        (1, 6),
        (2, 1),
        (2, 2),
        (2, 3),
        (2, 4),
        (2, 5),
        (2, 6),
        (3, 1),
        (3, 2),
        (3, 3),
        (3, 4),
        (3, 5),
        (3, 6),
        (4, 1),
        (4, 2),
        (4, 3),
        (4, 4),
        (4, 5),
        (4, 6),
        (5, 1),
        (5, 2),
        (6, 1),
        (6, 2)
    );
    unreachable!("direct weight gradient block {mr}×{nk} on {:?}", S::ISA)
}

/// One step of [`grad_kernel`], shaped as the forward's: the `N` input vectors at `o`
/// loaded first, then per output channel one `dy` vector and `N` fused multiply–adds. (With
/// the `dy` vectors held and the inputs streamed, LLVM kept the accumulators in memory: a
/// store after every FMA.) `MASKED`: the first `tail` lanes only, zeros in the others of
/// both operands, so that those add exactly 0.
///
/// # Safety
/// As [`Simd::grad_block`], for the floats at `x + cols[j] + o` and `dy + m·dy_stride + o`.
#[inline(always)]
unsafe fn grad_step<S: Simd, const M: usize, const N: usize, const MASKED: bool>(
    acc: &mut [[S::F32s; N]; M],
    x: *const f32,
    cols: &[usize; MAX_GNK],
    dy: *const f32,
    dy_stride: usize,
    o: usize,
    tail: usize,
) {
    // SAFETY: the caller's contract.
    unsafe {
        let load = |p: *const f32| {
            if MASKED {
                S::load_first(p, tail)
            } else {
                S::load(p)
            }
        };
        let mut xv = [S::splat(0.0); N];
        for (j, xv) in xv.iter_mut().enumerate() {
            *xv = load(x.add(cols[j] + o));
        }
        for (m, row) in acc.iter_mut().enumerate() {
            let d = load(dy.add(m * dy_stride + o));
            for (a, &xv) in row.iter_mut().zip(&xv) {
                *a = S::fma(d, xv, *a);
            }
        }
    }
}

/// The weight-gradient micro-kernel, once for every instruction set:
/// `out[m·out_stride + j] = Σ_rows Σ_{ow < width} dy[ys + m·dy_stride + ow] · x[xs + cols[j] + ow]`
/// for `m < M` output channels × `j < N` columns of `K`, in `M·N` vector accumulators (lanes
/// = consecutive `ow`; per vector step `N` loads of the input held in registers, `M` loads of
/// `dy` streamed through, `M·N` fused multiply–adds), then each accumulator's lanes summed
/// in lane order and stored. A row's last `width mod LANES` outputs are loaded through their
/// first lanes only (both operands), so nothing past a row is read. Always inlined into
/// `S::grad_block`'s `#[target_feature]` entry.
///
/// # Safety
/// As [`Simd::grad_block`].
#[inline(always)]
unsafe fn grad_kernel<S: Simd, const M: usize, const N: usize>(job: &GradBlock) {
    let lanes = S::LANES;
    let (full, tail) = (job.width / lanes, job.width % lanes);
    // SAFETY: the caller guarantees the CPU has `S::ISA` and `GradBlock`'s memory contract.
    unsafe {
        let mut acc = [[S::splat(0.0); N]; M];
        for &(xs, ys) in job.rows {
            let (x, dy) = (job.x.add(xs), job.dy.add(ys));
            for v in 0..full {
                let o = v * lanes;
                grad_step::<S, M, N, false>(&mut acc, x, &job.cols, dy, job.dy_stride, o, lanes);
            }
            if tail > 0 {
                let o = full * lanes;
                grad_step::<S, M, N, true>(&mut acc, x, &job.cols, dy, job.dy_stride, o, tail);
            }
        }
        let mut buf = [0.0f32; MAX_LANES];
        for (m, row) in acc.iter().enumerate() {
            for (j, &a) in row.iter().enumerate() {
                S::store(buf.as_mut_ptr(), a);
                *job.out.add(m * job.out_stride + j) = buf[..lanes].iter().sum();
            }
        }
    }
}
