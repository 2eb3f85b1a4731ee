//! Direct convolution for `f32` on x86-64 CPUs with AVX-512, without a column matrix: the
//! forward pass, the stride-1 input gradient (through [`super::conv`]'s flipped-kernel
//! rewrite, a forward convolution) and the strided input gradient, which is also the forward
//! of a transposed convolution ([`conv_input_grad_direct`]: one stride-1 correlation per
//! stride phase).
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
//! ## How
//! - `xp` is built once per call: per image and channel, each padded row is stored as `sw`
//!   *phases* of `Wq = ⌈Wp/sw⌉` values, phase `φ` holding padded columns `φ, φ+sw, …`. The
//!   input column of output `ow` and width tap `e` is then `(e·dw mod sw, ow + ⌊e·dw/sw⌋)`:
//!   consecutive outputs read consecutive floats, whatever the stride.
//! - A block of the output is `MR ≤ 8` output channels × `16·NV` consecutive `ow` (`NV ≤ 3`
//!   vectors of 16 lanes), held in `MR·NV ≤ 24` registers over the whole reduction
//!   `K = Cin·kD·kH·kW`: per tap, `NV` unaligned loads of input, `MR` broadcast weights (packed
//!   `K × MR` per channel block) and `MR·NV` fused multiply–adds. The last vector of a row is
//!   stored under a lane mask; lanes past the row read (and discard) whatever follows it in
//!   `xp`, which ends with slack for that.
//! - Tasks are output rows `(n, od, oh)`, spread over the rayon pool; each writes only its row
//!   of every output channel.
//!
//! The sums run over `(c, a, b, e)` in the same order for every output, in f32 with FMA, so
//! results differ from the im2col + GEMM path only by rounding (tests compare both with an
//! f64 reference).

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::conv::{ConvGeom, SharedPtr};

/// Output channels per register block.
const MR: usize = 8;
/// Vectors of 16 lanes per register block along the output width.
const NV: usize = 3;

/// Whether this CPU can run the direct kernel (checked once; `is_x86_feature_detected!`
/// caches).
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether [`conv_forward_direct`] is the faster choice for this geometry:
/// - not a 1×1 stride-1 convolution (that is a plain GEMM on the input itself);
/// - `8 ≤ Cout ≤ 64`: im2col's cost is per `K × P` column entry and the GEMM's per
///   `Cout × K × P`, so the copy weighs most when `Cout` is small; from 128 output channels
///   on, im2col + GEMM was faster (below). Under 8 the register block is mostly empty;
/// - `K = Cin·kD·kH·kW ≤ 2048` (a `K × 8` weight panel of ≤ 64 KiB, near L1) and rows of at
///   least 16 outputs (one full vector).
///
/// Measured (`examples`-style timing, batch 4, 2 threads, best of 15, direct vs im2col ms):
/// stem 12→64 k7 s2 @416×128 20.2 vs 25.0; 6→16 k7 s2 @416×128 3.6 vs 6.4; 3×3 64→64
/// @104×32 4.9 vs 5.3; 3×3 18→16 @416×128 6.9 vs 11.1; 3-D 3×3×3 64→32 @104×32×12 94 vs 134,
/// 32→32 @52×16×6 6.0 vs 9.0; but 3×3 128→128 @52×16 9.7 vs 7.6, 3×3 256→256 @26×8 8.7 vs
/// 5.5, 3×3 1536→512 @13×4 73 vs 21.
pub fn suits(g: &ConvGeom) -> bool {
    !g.is_pointwise()
        && (8..=64).contains(&g.c_out)
        && g.col_rows() <= 2048
        && g.output[2] >= 16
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
    /// Floats read past the last row by the widest masked block.
    const SLACK: usize = 16 * NV + 16;
}

/// Builds `xp` (see the module doc) for all images.
fn pad_input(x: &[f32], g: &ConvGeom, pd: Padded, parallel: bool) -> Box<[f32]> {
    let [di, hi, wi] = g.input;
    let [pz, py, px] = g.padding;
    let (chans, cl, rl) = (g.batch * g.c_in, pd.chan_len(), pd.row_len());
    let wp = wi + 2 * px;
    // Every element is written below (zero rows, rows with zero borders, slack), so the
    // buffer is not zeroed first: that memset was 4 % of the ResNet stem's time.
    let mut xp = Box::<[f32]>::new_uninit_slice(chans * cl + Padded::SLACK);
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

/// `w: (Cout, K)` → per block of `MR` output channels (the last one `Cout mod MR` wide), a
/// `K × mr` row-major panel; block `b` starts at `b·MR·K`.
fn pack_weights(w: &[f32], c_out: usize, k: usize) -> Vec<f32> {
    let mut wp = vec![0.0f32; c_out * k];
    for o0 in (0..c_out).step_by(MR) {
        let mr = MR.min(c_out - o0);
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

/// `y = (accumulate ? y : 0) + bias + conv(x, w)` for `f32` with the direct kernel.
/// Shapes as [`super::conv::conv_forward`]; the caller has checked the lengths and that
/// [`available`] holds.
pub(crate) fn conv_forward_direct(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    y: &mut [f32],
    g: &ConvGeom,
    accumulate: bool,
    parallel: bool,
) {
    assert!(available(), "conv_forward_direct: the CPU has no AVX-512");
    let pd = Padded::new(g);
    let xp = pad_input(x, g, pd, parallel);
    let k = g.col_rows();
    let wp = pack_weights(w, g.c_out, k);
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
        // SAFETY: `available()` was asserted; `row` obeys `Row`'s contract: the padding and
        // slack of `xp` cover every read, and this task writes only output row (n, od, oh).
        unsafe { row.run() };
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

/// The output row cut into blocks `(ow0, nv)` of `nv ≤ NV` vectors of 16 lanes: as many full
/// `NV`-vector blocks as fit, and a remainder of one vector merged with the block before it
/// into two of two (a single-vector block keeps the FMA units half busy).
fn width_blocks(wo: usize) -> Vec<(usize, usize)> {
    let nvec = wo.div_ceil(16);
    let mut sizes = vec![NV; nvec / NV];
    match nvec % NV {
        0 => {}
        1 if !sizes.is_empty() => {
            sizes.pop();
            sizes.extend([2, 2]);
        }
        r => sizes.push(r),
    }
    let mut ow0 = 0;
    sizes
        .into_iter()
        .map(|nv| {
            let b = (ow0, nv);
            ow0 += 16 * nv;
            b
        })
        .collect()
}

/// One output row of a direct convolution: all `channels` (in blocks of `MR`) × `width`
/// positions (in [`width_blocks`]), output channel `c` at `y + y_base + c·y_stride`.
struct Row<'a> {
    /// The padded input of this image, from its first element.
    x: &'a [f32],
    rows: &'a [usize],
    taps: &'a [usize],
    /// Packed weights (see [`pack_weights`]): block `c0` at `c0·k`, `k × mr`.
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
    /// The CPU has AVX-512F; every `rows[i] + taps[j] + width + 15` lies in `x`; the output
    /// row `y + y_base + c·y_stride + [0, width)` is in bounds and written by no other task.
    unsafe fn run(&self) {
        for (j0, nv) in width_blocks(self.width) {
            let lanes = (self.width - j0).min(16 * nv) - 16 * (nv - 1);
            let mask = if lanes >= 16 {
                u16::MAX
            } else {
                (1u16 << lanes) - 1
            };
            for c0 in (0..self.channels).step_by(MR) {
                let mr = MR.min(self.channels - c0);
                let mut init = [0.0f32; MR];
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
                    mask,
                    accumulate: self.accumulate,
                };
                // SAFETY: the caller's contract is `Block`'s.
                unsafe { dispatch(mr, nv, &job) };
            }
        }
    }
}

/// One register block's inputs. Memory contract: for every row offset `r`, tap `t` and vector
/// `v < NV`, `x[r + t + 16v .. +16]` lies in the first `x_len` floats; `w` holds `K × mr`
/// floats; `y + m·y_stride + 16v + lane` is writable for `m < mr`, `v < nv` and every lane set
/// in the mask (all lanes for `v < nv − 1`).
struct Block<'a> {
    x: *const f32,
    x_len: usize,
    rows: &'a [usize],
    taps: &'a [usize],
    w: *const f32,
    init: [f32; MR],
    y: *mut f32,
    y_stride: usize,
    mask: u16,
    accumulate: bool,
}

/// Runs the kernel instantiated for `mr` channels and `nv` vectors.
///
/// # Safety
/// The CPU has AVX-512F and `job` obeys [`Block`]'s contract.
unsafe fn dispatch(mr: usize, nv: usize, job: &Block) {
    debug_assert!(
        job.rows.iter().max().copied().unwrap_or(0)
            + job.taps.iter().max().copied().unwrap_or(0)
            + 16 * nv
            <= job.x_len
    );
    macro_rules! go {
        ($($m:literal),*) => {
            match (mr, nv) {
                $(
                    ($m, 1) => unsafe { kernel::<$m, 1>(job) },
                    ($m, 2) => unsafe { kernel::<$m, 2>(job) },
                    ($m, 3) => unsafe { kernel::<$m, 3>(job) },
                )*
                _ => unreachable!("direct conv block {mr}×{nv}"),
            }
        };
    }
    go!(1, 2, 3, 4, 5, 6, 7, 8)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn kernel<const M: usize, const V: usize>(job: &Block) {
    use std::arch::x86_64::*;
    // SAFETY: the caller guarantees AVX-512F and `Block`'s memory contract.
    unsafe {
        let mut acc = [[_mm512_setzero_ps(); V]; M];
        for (m, row) in acc.iter_mut().enumerate() {
            let b = _mm512_set1_ps(job.init[m]);
            for a in row.iter_mut() {
                *a = b;
            }
        }
        let mut wk = job.w;
        for &r in job.rows {
            let xr = job.x.add(r);
            for &t in job.taps {
                let xt = xr.add(t);
                let mut xv = [_mm512_setzero_ps(); V];
                for (v, xv) in xv.iter_mut().enumerate() {
                    *xv = _mm512_loadu_ps(xt.add(16 * v));
                }
                for (m, row) in acc.iter_mut().enumerate() {
                    let wv = _mm512_set1_ps(*wk.add(m));
                    for (a, &xv) in row.iter_mut().zip(&xv) {
                        *a = _mm512_fmadd_ps(wv, xv, *a);
                    }
                }
                wk = wk.add(M);
            }
        }
        for (m, row) in acc.iter().enumerate() {
            let yr = job.y.add(m * job.y_stride);
            for (v, &a) in row.iter().enumerate() {
                let p = yr.add(16 * v);
                let mask = if v + 1 == V { job.mask } else { u16::MAX };
                let a = if job.accumulate {
                    _mm512_add_ps(a, _mm512_maskz_loadu_ps(mask, p))
                } else {
                    a
                };
                _mm512_mask_storeu_ps(p, mask, a);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn kernel<const M: usize, const V: usize>(_job: &Block) {
    unreachable!("direct conv kernel without x86-64")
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

/// Whether [`conv_input_grad_direct`] takes this strided geometry: a stride above 1 on some
/// axis, 8–64 input channels (the register block runs over them), at most 2048 taps per
/// phase, and phase rows of at least 16 positions.
pub fn suits_input_grad(g: &ConvGeom) -> bool {
    if g.stride == [1, 1, 1] || !(8..=64).contains(&g.c_in) || g.x_len() == 0 || g.y_len() == 0 {
        return false;
    }
    let taps_max: usize = (0..3)
        .map(|a| g.kernel[a].div_ceil(g.stride[a]).max(1))
        .product();
    g.c_out * taps_max <= 2048 && g.input[2] / g.stride[2] >= 16
}

/// `dx = (accumulate ? dx : 0) + convᵀ(dy)` for a strided convolution, without col2im:
/// input positions split into `sD·sH·sW` phases (`i ≡ r mod s` per axis); each phase is a
/// stride-1 correlation of `dy` with the taps that reach it,
/// `dx[n, c, s·j + r] = Σ_{o, t ∈ T_r} w[o, c, t] · dy[n, o, j + off_t]`,
/// run by the same register-blocked kernel as the forward (blocks over input channels `c`).
/// Tasks are rows `(n, d, h)` of `dx`: the D and H phases pick the taps, the `sW` W phases of
/// the row are computed into a per-thread scratch and interleaved straight into the row
/// (measured on the stereo network's 3-D transposed conv 32→16 at 6×8×26: 7.1 ms with one
/// pass per phase over a phase-major buffer and then over `dx`, 2.1 ms this way). Shapes as
/// [`super::conv::conv_backward_input`].
pub(crate) fn conv_input_grad_direct(
    dy: &[f32],
    w: &[f32],
    dx: &mut [f32],
    g: &ConvGeom,
    accumulate: bool,
    parallel: bool,
) {
    assert!(
        available(),
        "conv_input_grad_direct: the CPU has no AVX-512"
    );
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
    // blocks of MR input channels) and reduction length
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
                for c0 in (0..cin).step_by(MR) {
                    let mr = MR.min(cin - c0);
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
            // SAFETY: AVX-512 asserted; the padding of `dyp` covers every read; `buf` holds
            // sw·Cin·J_w floats and this W phase writes its own Cin × len block of it.
            unsafe { row.run() };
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
