//! Convolution kernels on plain slices: one lowering for 2-D and 3-D, forward and backward.
//!
//! Everything is a 3-D convolution; a 2-D one is the same with depth `D = 1`, kernel depth 1,
//! stride 1, padding 0. Layouts are row-major (PyTorch):
//!
//! - input `x: (N, Cin, D, H, W)`, output `y: (N, Cout, Do, Ho, Wo)`,
//! - weight `w: (Cout, Cin, kD, kH, kW)`, read as the `Cout × K` matrix, `K = Cin·kD·kH·kW`,
//! - per axis `out = floor((in + 2p − d(k−1) − 1)/s) + 1`.
//!
//! ## Lowering
//! For each image `n` the `P = Do·Ho·Wo` output positions are cut into tiles of `T` columns
//! sized so the column buffer (`K × T`, see [`ConvOptions::scratch_bytes`]) stays in cache:
//!
//! - forward: `col = im2col(x[n], tile)` (`K × T`), then one GEMM per tile
//!   `y[n][:, tile] = W · col` written straight into the output (a `Cout × T` view with row
//!   stride `P`); a bias is written first and the GEMM accumulates onto it;
//! - input gradient: `dcol = Wᵀ · dy[n][:, tile]`, then `dx[n] += col2im(dcol)`;
//! - weight gradient: `dW += dy[n][:, tile] · colᵀ`, the columns recomputed tile by tile;
//! - a 1×1×1, stride-1, padding-0 convolution skips im2col: the tile of `x[n]` itself (a
//!   `Cin × T` view with row stride `P`) is the column matrix.
//!
//! The column buffer lives only inside a call (one per task); nothing is kept afterwards.
//!
//! For `f32` on CPUs with AVX-512, AVX2 + FMA or NEON, the forward and the input gradient of
//! convolutions with few output (resp. input) channels skip im2col / col2im altogether and
//! run the register-blocked kernel of [`super::direct_conv`], one generic body built for each
//! of those instruction sets (`RESFLOW_SIMD` picks one; see [`super::direct_conv::suits`] and
//! [`super::direct_conv::suits_input_grad`] for when, and why); so does the weight gradient
//! of a convolution with one output channel at high resolution, where its GEMM is a single
//! row ([`super::direct_conv::suits_weight_grad`], measured: with 16–64 output channels
//! im2col + GEMM is still the faster; [`super::direct_conv::conv_weight_grad_with`] is a
//! reduction over output positions in vector lanes).
//! [`ConvOptions::direct`] or `RESFLOW_CONV=im2col` turns all of that off; every other
//! weight gradient takes the path below.
//!
//! ## Parallelism (rayon)
//! - forward and weight gradient: tasks are `(n, tile)`; the tile count is raised (down to a
//!   minimum tile width) until the tasks share out evenly over the pool's threads;
//! - input gradient: col2im of different tiles overlaps, so tasks are `(n, channel group)`,
//!   each owning `dx[n][group]`, with the tiles walked sequentially inside; the channel
//!   group splits `Wᵀ` by rows;
//! - weight gradient: the tasks are cut into one contiguous chunk per thread, each chunk
//!   accumulates a private `dW` partial with its GEMMs, and the partials are summed in chunk
//!   order at the end (deterministic for a given thread count; the direct weight gradient's
//!   chunks come from the geometry alone, so its result does not depend on the thread count);
//! - every GEMM inside a rayon task is sequential. When there are too few tasks to share out
//!   (e.g. batch 1 and a single small tile) the tasks run one after the other and each GEMM
//!   uses faer's parallelism instead. Called from inside a rayon task, GEMMs are never parallel.
//!
//! ## Transposed convolution
//! `conv_transpose(x; W)` with `W: (Cin_t, Cout_t, k..)` is exactly the adjoint of the
//! convolution with the same weight memory read as `(Cout = Cin_t, Cin = Cout_t, k..)`, from
//! the transposed output size to the transposed input size. [`ConvGeom::transposed`] builds
//! that convolution's geometry, and then forward = [`conv_backward_input`], input gradient =
//! [`conv_forward`], weight gradient = [`conv_backward_weight`] with the roles of `x` and `dy`
//! swapped.

use rayon::prelude::*;

use std::any::TypeId;

use super::direct_conv;
use crate::tensor::Element;
use crate::tensor::gemm::{MatMut, MatRef, RawMatMut};

/// `s` as `&[f32]` when `T` is `f32`.
fn as_f32<T: 'static>(s: &[T]) -> Option<&[f32]> {
    // SAFETY: T and f32 are the same type, so the layout is the same.
    (TypeId::of::<T>() == TypeId::of::<f32>())
        .then(|| unsafe { std::slice::from_raw_parts(s.as_ptr().cast(), s.len()) })
}

/// `s` as `&mut [f32]` when `T` is `f32`.
fn as_f32_mut<T: 'static>(s: &mut [T]) -> Option<&mut [f32]> {
    // SAFETY: as in `as_f32`; the borrow is handed on.
    (TypeId::of::<T>() == TypeId::of::<f32>())
        .then(|| unsafe { std::slice::from_raw_parts_mut(s.as_mut_ptr().cast(), s.len()) })
}

/// The geometry of a batched 3-D convolution (2-D: `input[0] = kernel[0] = 1`).
///
/// Spatial arrays are `[depth, height, width]`. `output` obeys, per axis,
/// `output ≤ floor((input + 2·padding − dilation·(kernel − 1) − 1)/stride) + 1`
/// (equality for [`ConvGeom::new`]; a transposed convolution with output padding may ask for
/// fewer rows than the formula gives, see [`ConvGeom::transposed`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeom {
    /// Batch size `N`.
    pub batch: usize,
    /// Input channels `Cin` of the convolution.
    pub c_in: usize,
    /// Output channels `Cout` of the convolution.
    pub c_out: usize,
    /// Input size `[D, H, W]`.
    pub input: [usize; 3],
    /// Kernel size `[kD, kH, kW]`.
    pub kernel: [usize; 3],
    /// Stride per axis (≥ 1).
    pub stride: [usize; 3],
    /// Zero padding per axis, on both sides.
    pub padding: [usize; 3],
    /// Dilation per axis (≥ 1).
    pub dilation: [usize; 3],
    /// Output size `[Do, Ho, Wo]`.
    pub output: [usize; 3],
}

/// `floor((input + 2p − d(k−1) − 1)/s) + 1`, or `None` when the dilated kernel is larger than
/// the padded input (or a stride / dilation / kernel is zero).
pub fn conv_out_size(
    input: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
    dilation: usize,
) -> Option<usize> {
    if stride == 0 || dilation == 0 || kernel == 0 {
        return None;
    }
    let span = dilation * (kernel - 1) + 1;
    let padded = input + 2 * padding;
    if padded < span {
        None
    } else {
        Some((padded - span) / stride + 1)
    }
}

/// `(input − 1)·s − 2p + d(k−1) + output_padding + 1`, the output size of a transposed
/// convolution (PyTorch), or `None` if it is not positive or `output_padding ≥ max(s, d)`.
pub fn conv_transpose_out_size(
    input: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
    output_padding: usize,
    dilation: usize,
) -> Option<usize> {
    if stride == 0
        || dilation == 0
        || kernel == 0
        || input == 0
        || output_padding >= stride.max(dilation)
    {
        return None;
    }
    let full = (input - 1) * stride + dilation * (kernel - 1) + output_padding + 1;
    full.checked_sub(2 * padding).filter(|&o| o > 0)
}

impl ConvGeom {
    /// The geometry of a convolution, its output size from the formula. `Err` describes the
    /// first axis whose dilated kernel does not fit the padded input (or a zero
    /// stride / dilation / kernel / channel count).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        batch: usize,
        c_in: usize,
        c_out: usize,
        input: [usize; 3],
        kernel: [usize; 3],
        stride: [usize; 3],
        padding: [usize; 3],
        dilation: [usize; 3],
    ) -> Result<Self, String> {
        if c_in == 0 || c_out == 0 {
            return Err(format!("zero channels (Cin {c_in}, Cout {c_out})"));
        }
        let mut output = [0; 3];
        for a in 0..3 {
            if stride[a] == 0 || dilation[a] == 0 || kernel[a] == 0 {
                return Err(format!(
                    "kernel {kernel:?}, stride {stride:?} and dilation {dilation:?} must be positive"
                ));
            }
            output[a] = conv_out_size(input[a], kernel[a], stride[a], padding[a], dilation[a]).ok_or_else(|| {
                format!(
                    "kernel {kernel:?} with dilation {dilation:?} is larger than the padded input (input {input:?}, padding {padding:?})"
                )
            })?;
        }
        Ok(ConvGeom {
            batch,
            c_in,
            c_out,
            input,
            kernel,
            stride,
            padding,
            dilation,
            output,
        })
    }

    /// [`ConvGeom::new`] for a 2-D convolution (depth 1): `[h, w]` input, `[kh, kw]` kernel,
    /// and stride, padding, dilation per axis.
    #[allow(clippy::too_many_arguments)]
    pub fn new_2d(
        batch: usize,
        c_in: usize,
        c_out: usize,
        [h, w]: [usize; 2],
        [kh, kw]: [usize; 2],
        [sh, sw]: [usize; 2],
        [ph, pw]: [usize; 2],
        [dh, dw]: [usize; 2],
    ) -> Result<Self, String> {
        Self::new(
            batch,
            c_in,
            c_out,
            [1, h, w],
            [1, kh, kw],
            [1, sh, sw],
            [0, ph, pw],
            [1, dh, dw],
        )
    }

    /// The convolution whose adjoint is the transposed convolution of `x: (N, Cin_t, in..)`
    /// with `w: (Cin_t, Cout_t, k..)`: its input is the transposed output
    /// (`(in − 1)s − 2p + d(k−1) + output_padding + 1` per axis, `Cout_t` channels) and its
    /// output is the transposed input (`Cin_t` channels). `output_padding < max(s, d)`.
    #[allow(clippy::too_many_arguments)]
    pub fn transposed(
        batch: usize,
        c_in_t: usize,
        c_out_t: usize,
        input_t: [usize; 3],
        kernel: [usize; 3],
        stride: [usize; 3],
        padding: [usize; 3],
        output_padding: [usize; 3],
        dilation: [usize; 3],
    ) -> Result<Self, String> {
        if c_in_t == 0 || c_out_t == 0 {
            return Err(format!("zero channels (Cin {c_in_t}, Cout {c_out_t})"));
        }
        let mut out_t = [0; 3];
        for a in 0..3 {
            out_t[a] = conv_transpose_out_size(input_t[a], kernel[a], stride[a], padding[a], output_padding[a], dilation[a]).ok_or_else(|| {
                format!(
                    "no valid output size for input {input_t:?}, kernel {kernel:?}, stride {stride:?}, padding {padding:?}, output_padding {output_padding:?} (must be < max(stride, dilation)), dilation {dilation:?}"
                )
            })?;
        }
        // The adjoint convolution maps out_t → input_t; the formula gives input_t + floor(op/s)
        // ≥ input_t rows, so the extra ones (op ≥ s, only possible with dilation) are cropped.
        let g = ConvGeom {
            batch,
            c_in: c_out_t,
            c_out: c_in_t,
            input: out_t,
            kernel,
            stride,
            padding,
            dilation,
            output: input_t,
        };
        for a in 0..3 {
            let full = conv_out_size(out_t[a], kernel[a], stride[a], padding[a], dilation[a]);
            debug_assert!(matches!(full, Some(f) if f >= input_t[a]));
        }
        Ok(g)
    }

    /// `D·H·W` of the input.
    pub fn in_spatial(&self) -> usize {
        self.input.iter().product()
    }
    /// `P = Do·Ho·Wo`, the output positions per image.
    pub fn out_spatial(&self) -> usize {
        self.output.iter().product()
    }
    /// `kD·kH·kW`.
    pub fn kernel_spatial(&self) -> usize {
        self.kernel.iter().product()
    }
    /// `K = Cin·kD·kH·kW`, the rows of the column matrix.
    pub fn col_rows(&self) -> usize {
        self.c_in * self.kernel_spatial()
    }
    /// Elements of `x`: `N·Cin·D·H·W`.
    pub fn x_len(&self) -> usize {
        self.batch * self.c_in * self.in_spatial()
    }
    /// Elements of `y`: `N·Cout·Do·Ho·Wo`.
    pub fn y_len(&self) -> usize {
        self.batch * self.c_out * self.out_spatial()
    }
    /// Elements of `w`: `Cout·Cin·kD·kH·kW`.
    pub fn w_len(&self) -> usize {
        self.c_out * self.col_rows()
    }
    /// Multiply–adds of one forward pass: `N·Cout·K·P` (FLOPs are twice that).
    pub fn macs(&self) -> usize {
        self.batch * self.c_out * self.col_rows() * self.out_spatial()
    }
    /// A 1×1×1, stride-1, padding-0 convolution, whose column matrix is the input itself.
    pub fn is_pointwise(&self) -> bool {
        self.kernel == [1, 1, 1]
            && self.stride == [1, 1, 1]
            && self.padding == [0, 0, 0]
            && self.output == self.input
    }
}

/// Tuning knobs of the convolution kernels; [`Default`] is what the tensor ops use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvOptions {
    /// Budget in bytes of one task's column buffer; the tile width is
    /// `scratch_bytes / (K · size_of::<T>())` columns (at least [`ConvOptions::min_tile_cols`]).
    pub scratch_bytes: usize,
    /// Tiles are never narrower than this (unless the image has fewer positions), neither
    /// from the budget nor when splitting for load balance.
    pub min_tile_cols: usize,
    /// Upper bound on the tile width (tests use tiny values to exercise tile edges).
    pub max_tile_cols: usize,
    /// Use the rayon pool at all (tasks or parallel GEMMs).
    pub parallel: bool,
    /// Images with fewer than this many output positions `P` are convolved together: their
    /// columns side by side in one `K × N·P` matrix, so the forward and both gradients are
    /// one GEMM each, `N·P` wide (per image, ResNet's last stage at 208×64 gives GEMMs 14
    /// columns wide, and the weight gradient re-reads all of `dW` per image). 0 turns it off.
    /// The default, 32, is measured (batch 4, 2 threads, best of 7, per-image vs merged ms):
    /// at P = 14, 3×3 512→512 weight gradient 5.7–12.3 vs 2.4–2.5, 1×1 2048→512 input
    /// gradient 4.2–4.3 vs 2.5–2.8; at P = 52 and P = 208 the per-image tasks were faster
    /// (3×3 256→256 @13×4 forward 1.6–2.0 vs 2.5–3.7). A merged GEMM is split by output rows
    /// over the rayon pool. The weight gradient also merges when `2·P < Cout`
    /// (`merges_weight_grad`).
    pub merge_below: usize,
    /// Run `f32` forward convolutions (and stride-1 input gradients) that
    /// [`direct_conv::suits`], strided input gradients that
    /// [`direct_conv::suits_input_grad`], and weight gradients that
    /// [`direct_conv::suits_weight_grad`], with the direct kernels instead of im2col + GEMM /
    /// col2im, when the CPU has one of its instruction sets ([`direct_conv::selected_isa`]:
    /// AVX-512, AVX2 + FMA or NEON; `RESFLOW_SIMD` overrides the choice). Off, every
    /// convolution takes the im2col path (tests compare the two).
    pub direct: bool,
}

/// Default column-buffer budget per task (bytes). Measured with `CONV_BENCH_TILES=1` (one
/// forward tile, im2col + GEMM, one thread, best of 200, on a shared 2-core AVX-512 machine):
/// 512 KiB – 1 MiB is at or near the best for conv1 (k7, K = 588: ≈ 110 GFLOP/s per core),
/// 3×3 64→64 (≈ 115) and 1×1 256→64 (≈ 146); 3×3 256→256 (K = 2304) is flat within the
/// noise. Past 2 MiB (the per-core L2) every shape slows down.
pub const DEFAULT_SCRATCH_BYTES: usize = 1 << 20;

/// `false` when the environment variable `RESFLOW_CONV` is `im2col` (read once): every
/// convolution then takes the im2col + GEMM path, for timing the two side by side
/// (`RESFLOW_CONV=im2col resflow bench`).
fn direct_by_default() -> bool {
    static DIRECT: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *DIRECT.get_or_init(|| std::env::var("RESFLOW_CONV").map_or(true, |v| v != "im2col"))
}

impl Default for ConvOptions {
    fn default() -> Self {
        ConvOptions {
            scratch_bytes: DEFAULT_SCRATCH_BYTES,
            min_tile_cols: 64,
            max_tile_cols: usize::MAX,
            parallel: true,
            merge_below: 32,
            direct: direct_by_default(),
        }
    }
}

/// How a set of independent tasks is executed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Mode {
    /// rayon over the tasks, sequential GEMMs inside.
    Tasks,
    /// one task after the other; GEMMs parallel or not.
    Serial { par_gemm: bool },
}

fn threads(opts: &ConvOptions) -> usize {
    if opts.parallel {
        rayon::current_num_threads()
    } else {
        1
    }
}

/// Tasks share out "evenly" when every thread gets the same count, or there are so many
/// that the remainder hardly matters.
fn balanced(tasks: usize, threads: usize) -> bool {
    tasks >= threads && (tasks.is_multiple_of(threads) || tasks >= 4 * threads)
}

fn mode_for(tasks: usize, opts: &ConvOptions) -> Mode {
    let th = threads(opts);
    if th <= 1 || tasks == 0 {
        return Mode::Serial { par_gemm: false };
    }
    let nested = rayon::current_thread_index().is_some();
    if balanced(tasks, th) || (nested && tasks > 1) {
        Mode::Tasks
    } else {
        Mode::Serial { par_gemm: !nested }
    }
}

/// The tiling of the `P` output positions of each image.
#[derive(Clone, Copy, Debug)]
struct Tiling {
    tile: usize,
    ntiles: usize,
}

impl Tiling {
    fn range(&self, t: usize, p: usize) -> (usize, usize) {
        let p0 = t * self.tile;
        (p0, (p0 + self.tile).min(p))
    }
}

/// Tiles of at most `scratch_bytes / (rows · elem)` columns; when the `(batch × tile)` tasks
/// would not share out evenly, more (narrower, ≥ `min_tile_cols`) tiles.
fn plan_tiles(
    p: usize,
    rows: usize,
    elem: usize,
    balance_batch: Option<usize>,
    opts: &ConvOptions,
) -> Tiling {
    if p == 0 {
        return Tiling { tile: 1, ntiles: 0 };
    }
    let min_cols = opts.min_tile_cols.max(1).min(opts.max_tile_cols.max(1));
    let budget =
        (opts.scratch_bytes / (rows.max(1) * elem)).clamp(min_cols, opts.max_tile_cols.max(1));
    let mut ntiles = p.div_ceil(budget.min(p));
    let th = threads(opts);
    if let Some(batch) = balance_batch.filter(|&b| th > 1 && !balanced(b * ntiles, th)) {
        let mut n = ntiles;
        while n < p && p.div_ceil(n + 1) >= min_cols {
            n += 1;
            // the widths that n tiles actually get
            let nt = p.div_ceil(p.div_ceil(n));
            if balanced(batch * nt, th) {
                ntiles = nt;
                break;
            }
        }
    }
    let tile = p.div_ceil(ntiles);
    Tiling {
        tile,
        ntiles: p.div_ceil(tile),
    }
}

/// One column buffer per rayon worker for the duration of one kernel call, allocated on a
/// worker's first task. (rayon's `for_each_init` would allocate and zero one per split job:
/// dozens of megabytes per call, which profiles showed as a tenth of the stereo network's
/// time.) Tasks never call back into rayon while holding their buffer.
struct ScratchPool<T> {
    bufs: Vec<std::sync::Mutex<Vec<T>>>,
    len: usize,
}

impl<T: Element> ScratchPool<T> {
    fn new(len: usize) -> Self {
        let n = rayon::current_num_threads().max(1);
        ScratchPool {
            bufs: (0..n).map(|_| std::sync::Mutex::new(Vec::new())).collect(),
            len,
        }
    }

    /// Runs `f` with this worker's buffer of `len` elements (contents left by earlier tasks).
    fn with<R>(&self, f: impl FnOnce(&mut [T]) -> R) -> R {
        let i = rayon::current_thread_index().unwrap_or(0) % self.bufs.len();
        let mut b = self.bufs[i]
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if b.len() < self.len {
            b.resize(self.len, T::zero());
        }
        f(&mut b[..self.len])
    }
}

/// Runs `task(i, scratch, par_gemm)` for `i < tasks`, each task with a column buffer of
/// `scratch_len` elements that it owns for its duration (its contents are unspecified).
fn run_tasks<T: Element>(
    tasks: usize,
    scratch_len: usize,
    mode: Mode,
    task: impl Fn(usize, &mut [T], bool) + Sync,
) {
    match mode {
        Mode::Tasks => {
            let pool = ScratchPool::<T>::new(scratch_len);
            (0..tasks)
                .into_par_iter()
                .for_each(|i| pool.with(|s| task(i, s, false)))
        }
        Mode::Serial { par_gemm } => {
            let mut s = vec![T::zero(); scratch_len];
            for i in 0..tasks {
                task(i, &mut s, par_gemm);
            }
        }
    }
}

/// A raw output pointer that parallel tasks may share; each task writes a disjoint set of
/// elements. Accessed through [`SharedPtr::get`] so closures capture the wrapper (which is
/// `Sync`), not the bare pointer.
#[derive(Clone, Copy)]
pub(super) struct SharedPtr<T>(pub(super) *mut T);
// SAFETY: see the type's doc; every use writes only the elements its task owns.
unsafe impl<T: Send> Send for SharedPtr<T> {}
unsafe impl<T: Send> Sync for SharedPtr<T> {}
impl<T> SharedPtr<T> {
    pub(super) fn get(&self) -> *mut T {
        self.0
    }
}

/// A run of consecutive output positions with the same `(od, oh)`: tile columns
/// `off .. off + len` are output positions `(od, oh, ow0 .. ow0 + len)`.
#[derive(Clone, Copy, Debug)]
struct Segment {
    off: usize,
    od: usize,
    oh: usize,
    ow0: usize,
    len: usize,
}

fn segments(g: &ConvGeom, p0: usize, p1: usize) -> Vec<Segment> {
    let [_, ho, wo] = g.output;
    let mut segs = Vec::with_capacity((p1 - p0) / wo.max(1) + 2);
    let mut p = p0;
    while p < p1 {
        let ow0 = p % wo;
        let len = (wo - ow0).min(p1 - p);
        segs.push(Segment {
            off: p - p0,
            od: p / (ho * wo),
            oh: (p / wo) % ho,
            ow0,
            len,
        });
        p += len;
    }
    segs
}

/// For kernel offset `off = kw·dw − pw` along the width: the output columns `ow` whose input
/// column `ow·s + off` lies in `[0, w)`, as the half-open range `[lo, hi)`.
fn valid_cols(off: isize, s: usize, w: usize) -> (usize, usize) {
    let s = s as isize;
    let lo = if off >= 0 { 0 } else { (-off + s - 1) / s };
    let last = w as isize - 1 - off;
    let hi = if last < 0 { 0 } else { last / s + 1 };
    (lo as usize, (hi as usize).max(lo as usize))
}

/// Walks the `(channel, kd, kh, kw) × segment` pieces of one tile: for each row `r` of the
/// column matrix and each segment, calls `f(r, seg, src_row_start, (lo, hi))`, where
/// `src_row_start` is the index in the image of the input row `(c, id, ih, ·)` (or `None` when
/// that row is in the padding) and `lo..hi` are the segment columns with a valid input column.
#[inline]
fn for_each_piece(
    g: &ConvGeom,
    channels: usize,
    segs: &[Segment],
    mut f: impl FnMut(usize, &Segment, Option<usize>, isize, (usize, usize)),
) {
    let [di, hi, wi] = g.input;
    let [kd, kh, kw] = g.kernel;
    let [sd, sh, sw] = g.stride;
    let [pd, ph, pw] = g.padding;
    let [dd, dh, dw] = g.dilation;
    let chan = di * hi * wi;
    let mut r = 0;
    for c in 0..channels {
        for a in 0..kd {
            for b in 0..kh {
                for e in 0..kw {
                    let off_w = (e * dw) as isize - pw as isize;
                    let (vlo, vhi) = valid_cols(off_w, sw, wi);
                    for s in segs {
                        let id = (s.od * sd + a * dd) as isize - pd as isize;
                        let ih = (s.oh * sh + b * dh) as isize - ph as isize;
                        if id < 0 || id >= di as isize || ih < 0 || ih >= hi as isize {
                            f(r, s, None, off_w, (0, 0));
                            continue;
                        }
                        let lo = vlo.saturating_sub(s.ow0).min(s.len);
                        let hi_ = vhi.saturating_sub(s.ow0).clamp(lo, s.len);
                        f(
                            r,
                            s,
                            Some(c * chan + (id as usize * hi + ih as usize) * wi),
                            off_w,
                            (lo, hi_),
                        );
                    }
                    r += 1;
                }
            }
        }
    }
}

/// `dst[j] = src[j·s]`, `src.len() = (dst.len() − 1)·s + 1`; strides 1 and 2 (ResNet's
/// downsampling) get loops the compiler vectorises.
#[inline]
fn gather<T: Element>(dst: &mut [T], src: &[T], s: usize) {
    match s {
        1 => dst.copy_from_slice(src),
        2 => {
            let (last, head) = dst.split_last_mut().expect("non-empty run");
            for (d, pair) in head.iter_mut().zip(src.chunks_exact(2)) {
                *d = pair[0];
            }
            *last = src[src.len() - 1];
        }
        _ => {
            for (d, v) in dst.iter_mut().zip(src.iter().step_by(s)) {
                *d = *v;
            }
        }
    }
}

/// `dst[j·s] += src[j]`, the adjoint of [`gather`].
#[inline]
fn scatter_add<T: Element>(dst: &mut [T], src: &[T], s: usize) {
    match s {
        1 => {
            for (d, v) in dst.iter_mut().zip(src) {
                *d += *v;
            }
        }
        2 => {
            let (last, head) = src.split_last().expect("non-empty run");
            for (pair, v) in dst.chunks_exact_mut(2).zip(head) {
                pair[0] += *v;
            }
            let n = dst.len();
            dst[n - 1] += *last;
        }
        _ => {
            for (d, v) in dst.iter_mut().step_by(s).zip(src) {
                *d += *v;
            }
        }
    }
}

/// Fills `col` (`channels·kD·kH·kW × (p1 − p0)`, row-major) with the columns of output
/// positions `p0..p1` of one image `x_n` (`channels × D·H·W`):
/// `col[(c,a,b,e), p] = x_n[c, od·sd − pd + a·dd, oh·sh − ph + b·dh, ow·sw − pw + e·dw]`
/// (0 in the padding).
fn im2col_tile<T: Element>(
    x_n: &[T],
    g: &ConvGeom,
    channels: usize,
    segs: &[Segment],
    len: usize,
    col: &mut [T],
) {
    let sw = g.stride[2];
    for_each_piece(g, channels, segs, |r, s, src, off_w, (lo, hi)| {
        let dst = &mut col[r * len + s.off..][..s.len];
        let Some(src) = src else {
            dst.fill(T::zero());
            return;
        };
        dst[..lo].fill(T::zero());
        dst[hi..].fill(T::zero());
        let i0 = (((s.ow0 + lo) * sw) as isize + off_w) as usize;
        let n = hi - lo;
        if n == 0 {
            return;
        }
        let row = &x_n[src..];
        gather(&mut dst[lo..hi], &row[i0..i0 + (n - 1) * sw + 1], sw);
    });
}

/// The adjoint of [`im2col_tile`]: `dx_n[c, id, ih, iw] += col[(c,a,b,e), p]` for every
/// column entry that is not padding.
fn col2im_tile<T: Element>(
    col: &[T],
    g: &ConvGeom,
    channels: usize,
    segs: &[Segment],
    len: usize,
    dx_n: &mut [T],
) {
    let sw = g.stride[2];
    for_each_piece(g, channels, segs, |r, s, dst, off_w, (lo, hi)| {
        let Some(dst) = dst else { return };
        let n = hi - lo;
        if n == 0 {
            return;
        }
        let src = &col[r * len + s.off..][lo..hi];
        let i0 = (((s.ow0 + lo) * sw) as isize + off_w) as usize;
        let row = &mut dx_n[dst..];
        scatter_add(&mut row[i0..i0 + (n - 1) * sw + 1], src, sw);
    });
}

/// `col = im2col(x_n)`: the full `K × P` column matrix (row-major) of one image
/// `x_n: (Cin, D, H, W)`, `col[(c,a,b,e), (od,oh,ow)] = x_n[c, od·sd − pd + a·dd, …]`, zero
/// in the padding. (The convolution kernels never build it whole; this is for tests.)
pub fn im2col<T: Element>(x_n: &[T], g: &ConvGeom, col: &mut [T]) {
    let (k, p) = (g.col_rows(), g.out_spatial());
    assert_eq!(
        x_n.len(),
        g.c_in * g.in_spatial(),
        "im2col: x_n has {} elements, geometry {g:?}",
        x_n.len()
    );
    assert_eq!(
        col.len(),
        k * p,
        "im2col: col has {} elements, expected {k}×{p}",
        col.len()
    );
    im2col_tile(x_n, g, g.c_in, &segments(g, 0, p), p, col);
}

/// Columns `p0..p1` of [`im2col`] only (`col: K × (p1 − p0)`, row-major): the tile the
/// kernels build per task (public for benchmarks that time one tile).
pub fn im2col_cols<T: Element>(x_n: &[T], g: &ConvGeom, p0: usize, p1: usize, col: &mut [T]) {
    let (k, p) = (g.col_rows(), g.out_spatial());
    assert!(
        p0 <= p1 && p1 <= p,
        "im2col_cols: columns {p0}..{p1} of {p}"
    );
    assert_eq!(
        x_n.len(),
        g.c_in * g.in_spatial(),
        "im2col_cols: x_n has {} elements, geometry {g:?}",
        x_n.len()
    );
    assert_eq!(
        col.len(),
        k * (p1 - p0),
        "im2col_cols: col has {} elements, expected {k}×{}",
        col.len(),
        p1 - p0
    );
    im2col_tile(x_n, g, g.c_in, &segments(g, p0, p1), p1 - p0, col);
}

/// `x_n += col2im(col)`, the adjoint of [`im2col`]: every entry of the `K × P` column matrix
/// is added to the input element it was read from (padding entries are dropped).
pub fn col2im<T: Element>(col: &[T], g: &ConvGeom, x_n: &mut [T]) {
    let (k, p) = (g.col_rows(), g.out_spatial());
    assert_eq!(
        x_n.len(),
        g.c_in * g.in_spatial(),
        "col2im: x_n has {} elements, geometry {g:?}",
        x_n.len()
    );
    assert_eq!(
        col.len(),
        k * p,
        "col2im: col has {} elements, expected {k}×{p}",
        col.len()
    );
    col2im_tile(col, g, g.c_in, &segments(g, 0, p), p, x_n);
}

#[track_caller]
pub(super) fn check_lens(what: &str, g: &ConvGeom, lens: &[(&str, usize, usize)]) {
    for &(name, got, want) in lens {
        assert_eq!(
            got, want,
            "{what}: {name} has {got} elements, geometry {g:?} needs {want}"
        );
    }
}

/// Whether the images of this call are convolved together (see [`ConvOptions::merge_below`]).
fn merges(g: &ConvGeom, opts: &ConvOptions) -> bool {
    mergeable(g) && g.out_spatial() < opts.merge_below
}

/// Whether merging could apply at all: more than one image, and output positions.
fn mergeable(g: &ConvGeom) -> bool {
    g.batch > 1 && g.out_spatial() > 0
}

/// [`merges`] for the weight gradient, which also merges when the output has fewer than
/// `Cout / 2` positions (and merging is on, `merge_below > 0`): per image, the GEMM writes the
/// whole `Cout × K` gradient and is only `P` deep, so with a large kernel and few positions
/// the traffic on `dW` outweighs the copies that merging costs. Measured (batch 4, 2
/// threads, `examples`-style timing, median of 5): 3×3 1536→512 at 13×4 (a decoder layer of
/// ResFlowNet at 208×64), per image 52–53 ms, merged 34–43 ms.
fn merges_weight_grad(g: &ConvGeom, opts: &ConvOptions) -> bool {
    merges(g, opts) || (opts.merge_below > 0 && mergeable(g) && 2 * g.out_spatial() < g.c_out)
}

/// The columns of all images side by side: `col[r, n·P + q] = im2col(x[n])[r, q]`
/// (`K × N·P`, row-major).
fn merged_columns<T: Element>(x: &[T], g: &ConvGeom) -> Vec<T> {
    let (k, p, s_in) = (g.col_rows(), g.out_spatial(), g.in_spatial());
    let np = g.batch * p;
    let mut col = vec![T::zero(); k * np];
    let mut one = vec![T::zero(); k * p];
    let segs = segments(g, 0, p);
    for n in 0..g.batch {
        im2col_tile(
            &x[n * g.c_in * s_in..][..g.c_in * s_in],
            g,
            g.c_in,
            &segs,
            p,
            &mut one,
        );
        for (r, row) in one.chunks_exact(p).enumerate() {
            col[r * np + n * p..][..p].copy_from_slice(row);
        }
    }
    col
}

/// `y: (N, C, P)` as the `C × N·P` matrix `y_all[c, n·P + q] = y[n, c, q]` (row-major).
fn merged_outputs<T: Element>(y: &[T], c: usize, p: usize) -> Vec<T> {
    let np = y.len() / c;
    let mut all = vec![T::zero(); c * np];
    for (n, y_n) in y.chunks_exact(c * p).enumerate() {
        for (o, y_o) in y_n.chunks_exact(p).enumerate() {
            all[o * np + n * p..][..p].copy_from_slice(y_o);
        }
    }
    all
}

/// `c (+)= a·b` for a row-major `c` of `m × n` (`a: m × k`, `b: k × n`, any strides): with
/// more than one thread, `c`'s rows are cut into one block per thread and each block is a
/// serial GEMM in its own rayon task. The merged-image GEMMs are wide and few; faer's own
/// threading of a lone GEMM scaled worse over the two cores than this split (measured on
/// the merged weight gradient of a 3×3 256→256 at 13×4, batch 4).
fn gemm_split_rows<T: Element>(
    c: &mut [T],
    (m, n): (usize, usize),
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    accumulate: bool,
    opts: &ConvOptions,
) {
    let th = threads(opts);
    if th <= 1 || m < 2 * 16 {
        let par = th > 1 && rayon::current_thread_index().is_none();
        T::gemm(MatMut::row_major(c, m, n), a, b, T::one(), accumulate, par);
        return;
    }
    // blocks of whole 16-row panels, one per thread
    let rows_per = m.div_ceil(th).div_ceil(16) * 16;
    c.par_chunks_mut(rows_per * n)
        .enumerate()
        .for_each(|(i, cb)| {
            let (r0, rows) = (i * rows_per, cb.len() / n);
            let ab = MatRef::new(
                &a.data[r0 * a.row_stride..],
                rows,
                a.cols,
                a.row_stride,
                a.col_stride,
            );
            T::gemm(
                MatMut::row_major(cb, rows, n),
                ab,
                b,
                T::one(),
                accumulate,
                false,
            );
        });
}

/// Forward convolution, overwriting `y`:
/// `y[n, o, q] = bias[o] + Σ_{c,a,b,e} w[o, c, a, b, e] · x[n, c, q·s − p + (a,b,e)·d]`.
///
/// `x: (N, Cin, D, H, W)`, `w: (Cout, Cin, kD, kH, kW)`, `bias: (Cout)`,
/// `y: (N, Cout, Do, Ho, Wo)`, all row-major slices.
pub fn conv_forward<T: Element>(
    x: &[T],
    w: &[T],
    bias: Option<&[T]>,
    y: &mut [T],
    g: &ConvGeom,
    opts: &ConvOptions,
) {
    conv_forward_into(x, w, bias, y, g, false, opts);
}

/// [`conv_forward`], adding into `y` instead when `accumulate` (then without bias).
fn conv_forward_into<T: Element>(
    x: &[T],
    w: &[T],
    bias: Option<&[T]>,
    y: &mut [T],
    g: &ConvGeom,
    accumulate: bool,
    opts: &ConvOptions,
) {
    debug_assert!(!(accumulate && bias.is_some()));
    check_lens(
        "conv_forward",
        g,
        &[
            ("x", x.len(), g.x_len()),
            ("w", w.len(), g.w_len()),
            ("y", y.len(), g.y_len()),
        ],
    );
    if let Some(b) = bias {
        assert_eq!(
            b.len(),
            g.c_out,
            "conv_forward: bias has {} elements, Cout is {}",
            b.len(),
            g.c_out
        );
    }
    if opts.direct
        && direct_conv::suits(g)
        && direct_conv::available()
        && let (Some(x), Some(w), Some(y)) = (as_f32(x), as_f32(w), as_f32_mut(y))
    {
        let bias = bias.map(|b| as_f32(b).expect("bias has the element type of x"));
        direct_conv::conv_forward_direct(x, w, bias, y, g, accumulate, threads(opts) > 1);
        return;
    }
    let (k, p, s_in, cout) = (g.col_rows(), g.out_spatial(), g.in_spatial(), g.c_out);
    if merges(g, opts) {
        // y_all (Cout × N·P) = W · col_all, then y[n, o, q] (+)= y_all[o, n·P + q] (+ bias)
        let np = g.batch * p;
        let col = merged_columns(x, g);
        let mut y_all = vec![T::zero(); cout * np];
        gemm_split_rows(
            &mut y_all,
            (cout, np),
            MatRef::row_major(w, cout, k),
            MatRef::row_major(&col, k, np),
            false,
            opts,
        );
        for (n, y_n) in y.chunks_exact_mut(cout * p).enumerate() {
            for (o, y_o) in y_n.chunks_exact_mut(p).enumerate() {
                let src = &y_all[o * np + n * p..][..p];
                let b = bias.map_or(T::zero(), |b| b[o]);
                if accumulate {
                    y_o.iter_mut().zip(src).for_each(|(d, &v)| *d += v);
                } else {
                    y_o.iter_mut().zip(src).for_each(|(d, &v)| *d = v + b);
                }
            }
        }
        return;
    }
    let pointwise = g.is_pointwise();
    let tiling = plan_tiles(p, k, size_of::<T>(), Some(g.batch), opts);
    let tasks = g.batch * tiling.ntiles;
    let scratch = if pointwise { 0 } else { k * tiling.tile };
    let y_ptr = SharedPtr(y.as_mut_ptr());
    let wm = MatRef::row_major(w, cout, k);
    run_tasks::<T>(tasks, scratch, mode_for(tasks, opts), |i, col, par_gemm| {
        let (n, t) = (i / tiling.ntiles, i % tiling.ntiles);
        let (p0, p1) = tiling.range(t, p);
        let len = p1 - p0;
        let x_n = &x[n * g.c_in * s_in..][..g.c_in * s_in];
        let cols = if pointwise {
            MatRef::new(&x_n[p0..], g.c_in, len, p, 1)
        } else {
            im2col_tile(
                x_n,
                g,
                g.c_in,
                &segments(g, p0, p1),
                len,
                &mut col[..k * len],
            );
            MatRef::row_major(&col[..k * len], k, len)
        };
        // SAFETY: task (n, t) writes exactly y[n, :, p0..p1], disjoint from every other task,
        // and in bounds of `y` (checked length): base n·Cout·P + p0, rows of stride P.
        unsafe {
            let base = y_ptr.get().add(n * cout * p + p0);
            if let Some(b) = bias {
                for (o, &bo) in b.iter().enumerate() {
                    std::slice::from_raw_parts_mut(base.add(o * p), len).fill(bo);
                }
            }
            let out = RawMatMut {
                ptr: base,
                rows: cout,
                cols: len,
                row_stride: p as isize,
                col_stride: 1,
            };
            T::gemm_raw(
                out,
                wm,
                cols,
                T::one(),
                accumulate || bias.is_some(),
                par_gemm,
            );
        }
    });
}

/// Splits `c` channels into `groups` contiguous ranges, the first ones one larger.
fn channel_range(c: usize, groups: usize, i: usize) -> (usize, usize) {
    let (q, r) = (c / groups, c % groups);
    let start = i * q + i.min(r);
    (start, start + q + usize::from(i < r))
}

/// Input gradient of the convolution (its adjoint in `x`), `dx = (accumulate ? dx : 0) + convᵀ(dy)`:
/// `dx[n, c, i] += Σ_{o, q, (a,b,e) : q·s − p + (a,b,e)·d = i} w[o, c, a, b, e] · dy[n, o, q]`.
///
/// `dy: (N, Cout, Do, Ho, Wo)`, `w: (Cout, Cin, kD, kH, kW)`, `dx: (N, Cin, D, H, W)`.
/// This is also the forward pass of the transposed convolution (see the module docs).
pub fn conv_backward_input<T: Element>(
    dy: &[T],
    w: &[T],
    dx: &mut [T],
    g: &ConvGeom,
    accumulate: bool,
    opts: &ConvOptions,
) {
    check_lens(
        "conv_backward_input",
        g,
        &[
            ("dy", dy.len(), g.y_len()),
            ("w", w.len(), g.w_len()),
            ("dx", dx.len(), g.x_len()),
        ],
    );
    let (k, p, s_in, cout, ks) = (
        g.col_rows(),
        g.out_spatial(),
        g.in_spatial(),
        g.c_out,
        g.kernel_spatial(),
    );
    if g.batch == 0 || s_in == 0 {
        return;
    }
    if let Some(flipped) = flipped_geometry(g) {
        // Stride 1: the adjoint is itself a convolution, of dy with the flipped, transposed
        // kernel and padding d(k−1)−p. Its GEMMs are Cout·k³ deep (the forward's shape)
        // instead of Cout deep followed by a col2im scatter.
        let wt = flip_transpose_kernel(w, g);
        conv_forward_into(dy, &wt, None, dx, &flipped, accumulate, opts);
        return;
    }
    if opts.direct
        && direct_conv::suits_input_grad(g)
        && direct_conv::available()
        && let (Some(dy), Some(w), Some(dx)) = (as_f32(dy), as_f32(w), as_f32_mut(dx))
    {
        direct_conv::conv_input_grad_direct(dy, w, dx, g, accumulate, threads(opts) > 1);
        return;
    }
    if !accumulate {
        dx.fill(T::zero());
    }
    if p == 0 {
        return;
    }
    if merges(g, opts) {
        // dcol_all (K × N·P) = Wᵀ · dy_all, then dx[n] += col2im(dcol_all[:, n·P..(n+1)·P])
        let np = g.batch * p;
        let dy_all = merged_outputs(dy, cout, p);
        let mut dcol = vec![T::zero(); k * np];
        gemm_split_rows(
            &mut dcol,
            (k, np),
            MatRef::row_major(w, cout, k).t(),
            MatRef::row_major(&dy_all, cout, np),
            false,
            opts,
        );
        let segs = segments(g, 0, p);
        let mut one = vec![T::zero(); k * p];
        for (n, dx_n) in dx.chunks_exact_mut(g.c_in * s_in).enumerate() {
            for (r, row) in one.chunks_exact_mut(p).enumerate() {
                row.copy_from_slice(&dcol[r * np + n * p..][..p]);
            }
            col2im_tile(&one, g, g.c_in, &segs, p, dx_n);
        }
        return;
    }
    let pointwise = g.is_pointwise();
    // Tasks (n, channel group), each owning dx[n][group]; enough groups to share out.
    let th = threads(opts);
    let mut groups = 1;
    if th > 1 && !balanced(g.batch, th) {
        while groups < g.c_in && !balanced(g.batch * groups, th) {
            groups += 1;
        }
    }
    let tasks = g.batch * groups;
    let max_rows = g.c_in.div_ceil(groups) * ks;
    let tiling = plan_tiles(p, max_rows, size_of::<T>(), None, opts);
    let scratch = if pointwise { 0 } else { max_rows * tiling.tile };
    let mode = mode_for(tasks, opts);
    // Chunks of dx, one per task, in task order (n major, group minor).
    let mut chunks: Vec<(usize, usize, &mut [T])> = Vec::with_capacity(tasks);
    for (n, dx_n) in dx.chunks_mut(g.c_in * s_in).enumerate() {
        let mut rest = dx_n;
        for gi in 0..groups {
            let (c0, c1) = channel_range(g.c_in, groups, gi);
            let (head, tail) = rest.split_at_mut((c1 - c0) * s_in);
            chunks.push((n, c0, head));
            rest = tail;
        }
    }
    let work = |(n, c0, dx_g): &mut (usize, usize, &mut [T]), col: &mut [T], par_gemm: bool| {
        let nch = dx_g.len() / s_in;
        let rows = nch * ks;
        let dy_n = &dy[*n * cout * p..][..cout * p];
        // Wᵀ restricted to the rows (c, a, b, e) of channels c0..c0+nch.
        let wt = MatRef::new(&w[*c0 * ks..], rows, cout, 1, k);
        for t in 0..tiling.ntiles {
            let (p0, p1) = tiling.range(t, p);
            let len = p1 - p0;
            let dyt = MatRef::new(&dy_n[p0..], cout, len, p, 1);
            if pointwise {
                let out = MatMut::new(&mut dx_g[p0..], nch, len, p, 1);
                T::gemm(out, wt, dyt, T::one(), true, par_gemm);
            } else {
                let dcol = &mut col[..rows * len];
                T::gemm(
                    MatMut::row_major(dcol, rows, len),
                    wt,
                    dyt,
                    T::one(),
                    false,
                    par_gemm,
                );
                col2im_tile(dcol, g, nch, &segments(g, p0, p1), len, dx_g);
            }
        }
    };
    match mode {
        Mode::Tasks => {
            let pool = ScratchPool::<T>::new(scratch);
            chunks
                .par_iter_mut()
                .for_each(|c| pool.with(|s| work(c, s, false)))
        }
        Mode::Serial { par_gemm } => {
            let mut s = vec![T::zero(); scratch];
            for c in chunks.iter_mut() {
                work(c, &mut s, par_gemm);
            }
        }
    }
}

/// For a stride-1 convolution (not pointwise) whose output is its full formula size, the
/// geometry of its adjoint as a convolution: `dy (N, Cout, out..) → dx (N, Cin, in..)` with
/// the same kernel and dilation and padding `d(k−1) − p` (which must be ≥ 0).
pub(super) fn flipped_geometry(g: &ConvGeom) -> Option<ConvGeom> {
    if g.stride != [1, 1, 1] || g.is_pointwise() {
        return None;
    }
    let mut pad = [0; 3];
    for (a, pad_a) in pad.iter_mut().enumerate() {
        let reach = g.dilation[a] * (g.kernel[a] - 1);
        if g.padding[a] > reach
            || conv_out_size(g.input[a], g.kernel[a], 1, g.padding[a], g.dilation[a])
                != Some(g.output[a])
        {
            return None;
        }
        *pad_a = reach - g.padding[a];
    }
    let f = ConvGeom::new(
        g.batch,
        g.c_out,
        g.c_in,
        g.output,
        g.kernel,
        [1, 1, 1],
        pad,
        g.dilation,
    )
    .ok()?;
    (f.output == g.input).then_some(f)
}

/// `wt[c, o, a, b, e] = w[o, c, kD−1−a, kH−1−b, kW−1−e]`: `(Cout, Cin, k..)` → `(Cin, Cout, k..)`.
pub(super) fn flip_transpose_kernel<T: Element>(w: &[T], g: &ConvGeom) -> Vec<T> {
    let ks = g.kernel_spatial();
    let mut wt = vec![T::zero(); w.len()];
    for o in 0..g.c_out {
        for c in 0..g.c_in {
            let src = &w[(o * g.c_in + c) * ks..][..ks];
            let dst = &mut wt[(c * g.c_out + o) * ks..][..ks];
            for (d, s) in dst.iter_mut().zip(src.iter().rev()) {
                *d = *s;
            }
        }
    }
    wt
}

/// Weight gradient of the convolution, `dw = (accumulate ? dw : 0) + Σ_n dy[n] · colᵀ(x[n])`:
/// `dw[o, c, a, b, e] += Σ_{n, q} dy[n, o, q] · x[n, c, q·s − p + (a,b,e)·d]`.
///
/// `x: (N, Cin, D, H, W)`, `dy: (N, Cout, Do, Ho, Wo)`, `dw: (Cout, Cin, kD, kH, kW)`.
pub fn conv_backward_weight<T: Element>(
    x: &[T],
    dy: &[T],
    dw: &mut [T],
    g: &ConvGeom,
    accumulate: bool,
    opts: &ConvOptions,
) {
    check_lens(
        "conv_backward_weight",
        g,
        &[
            ("x", x.len(), g.x_len()),
            ("dy", dy.len(), g.y_len()),
            ("dw", dw.len(), g.w_len()),
        ],
    );
    if opts.direct
        && direct_conv::suits_weight_grad(g)
        && direct_conv::available()
        && let (Some(x), Some(dy), Some(dw)) = (as_f32(x), as_f32(dy), as_f32_mut(dw))
    {
        direct_conv::conv_weight_grad_direct(x, dy, dw, g, accumulate, threads(opts) > 1);
        return;
    }
    let (k, p, s_in, cout) = (g.col_rows(), g.out_spatial(), g.in_spatial(), g.c_out);
    if merges_weight_grad(g, opts) {
        // dW (+)= dy_all · col_allᵀ, dy_all[o, n·P + q] = dy[n, o, q]: one GEMM N·P deep
        let np = g.batch * p;
        let col = merged_columns(x, g);
        let dy_all = merged_outputs(dy, cout, p);
        gemm_split_rows(
            dw,
            (cout, k),
            MatRef::row_major(&dy_all, cout, np),
            MatRef::row_major(&col, k, np).t(),
            accumulate,
            opts,
        );
        return;
    }
    let pointwise = g.is_pointwise();
    let tiling = plan_tiles(p, k, size_of::<T>(), Some(g.batch), opts);
    let tasks = g.batch * tiling.ntiles;
    if tasks == 0 {
        if !accumulate {
            dw.fill(T::zero());
        }
        return;
    }
    let scratch = if pointwise { 0 } else { k * tiling.tile };
    // One task: dw_part (+)= dy[n][:, tile] · col(tile)ᵀ.
    let task = |i: usize, col: &mut [T], part: &mut [T], acc: bool, par_gemm: bool| {
        let (n, t) = (i / tiling.ntiles, i % tiling.ntiles);
        let (p0, p1) = tiling.range(t, p);
        let len = p1 - p0;
        let x_n = &x[n * g.c_in * s_in..][..g.c_in * s_in];
        let dyt = MatRef::new(&dy[n * cout * p + p0..], cout, len, p, 1);
        let colt = if pointwise {
            MatRef::new(&x_n[p0..], len, g.c_in, 1, p)
        } else {
            im2col_tile(
                x_n,
                g,
                g.c_in,
                &segments(g, p0, p1),
                len,
                &mut col[..k * len],
            );
            MatRef::new(&col[..k * len], len, k, 1, len)
        };
        T::gemm(
            MatMut::row_major(part, cout, k),
            dyt,
            colt,
            T::one(),
            acc,
            par_gemm,
        );
    };
    match mode_for(tasks, opts) {
        Mode::Serial { par_gemm } => {
            let mut col = vec![T::zero(); scratch];
            for i in 0..tasks {
                task(i, &mut col, dw, accumulate || i > 0, par_gemm);
            }
        }
        Mode::Tasks => {
            // One contiguous chunk of tasks per thread, each with a private partial sum.
            let nchunks = threads(opts).min(tasks);
            let partials: Vec<Vec<T>> = (0..nchunks)
                .into_par_iter()
                .map(|c| {
                    let (t0, t1) = (c * tasks / nchunks, (c + 1) * tasks / nchunks);
                    let mut col = vec![T::zero(); scratch];
                    let mut part = vec![T::zero(); dw.len()];
                    for i in t0..t1 {
                        task(i, &mut col, &mut part, i > t0, false);
                    }
                    part
                })
                .collect();
            let mut parts = partials.iter();
            let first = parts.next().expect("at least one chunk");
            if accumulate {
                dw.iter_mut().zip(first).for_each(|(d, v)| *d += *v);
            } else {
                dw.copy_from_slice(first);
            }
            for part in parts {
                dw.iter_mut().zip(part).for_each(|(d, v)| *d += *v);
            }
        }
    }
}

/// Bias gradient, `db = (accumulate ? db : 0) + Σ_{n, q} dy[n, o, q]` for `dy: (N, Cout, P)`.
pub fn bias_backward<T: Element>(
    dy: &[T],
    db: &mut [T],
    batch: usize,
    c_out: usize,
    positions: usize,
    accumulate: bool,
) {
    assert_eq!(
        dy.len(),
        batch * c_out * positions,
        "bias_backward: dy has {} elements, expected {batch}×{c_out}×{positions}",
        dy.len()
    );
    assert_eq!(
        db.len(),
        c_out,
        "bias_backward: db has {} elements, Cout is {c_out}",
        db.len()
    );
    if !accumulate {
        db.fill(T::zero());
    }
    if positions == 0 {
        return;
    }
    for (i, row) in dy.chunks(positions).enumerate() {
        db[i % c_out] += row.iter().copied().sum::<T>();
    }
}

/// Transposed convolution forward, overwriting `y`: with `g` from [`ConvGeom::transposed`],
/// `y = bias + convᵀ(x)`, i.e.
/// `y[n, o, i·s − p + (a,b,e)·d] += x[n, c, i] · w[c, o, a, b, e]`.
///
/// `x: (N, Cin_t, in..) = (N, g.c_out, g.output)`, `w: (Cin_t, Cout_t, k..)`,
/// `bias: (Cout_t)`, `y: (N, Cout_t, out_t..) = (N, g.c_in, g.input)`.
pub fn conv_transpose_forward<T: Element>(
    x: &[T],
    w: &[T],
    bias: Option<&[T]>,
    y: &mut [T],
    g: &ConvGeom,
    opts: &ConvOptions,
) {
    check_lens(
        "conv_transpose_forward",
        g,
        &[
            ("x", x.len(), g.y_len()),
            ("w", w.len(), g.w_len()),
            ("y", y.len(), g.x_len()),
        ],
    );
    let s = g.in_spatial();
    match bias {
        Some(b) => {
            assert_eq!(
                b.len(),
                g.c_in,
                "conv_transpose_forward: bias has {} elements, Cout is {}",
                b.len(),
                g.c_in
            );
            for (i, row) in y.chunks_mut(s.max(1)).enumerate() {
                row.fill(b[i % g.c_in]);
            }
            conv_backward_input(x, w, y, g, true, opts);
        }
        None => conv_backward_input(x, w, y, g, false, opts),
    }
}
