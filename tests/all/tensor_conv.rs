//! The slice-level convolution kernels (`resflow::tensor::kernels::conv`, `direct_conv` with
//! every instruction set the CPU runs)
//! against the crate's naive nested loops (`resflow::tensor::kernels::reference`), over
//! awkward geometries (odd sizes, strides that do not divide, C == H == W, batch 1,
//! dilation, rectangular kernels, 2-D and 3-D, 1×1 fast path) and awkward tilings (tiles of
//! a few columns, tiles cut mid-row, serial / parallel / nested in a rayon pool of 1, 2 or 3
//! threads); plus adjointness in f64:
//! ⟨conv(x), y⟩ = ⟨x, convᵀ(y)⟩, ⟨conv(x; w), y⟩ = ⟨w, dW(x, y)⟩, ⟨im2col x, c⟩ = ⟨x, col2im c⟩,
//! and the transposed convolution against its own naive scatter formula (PyTorch's,
//! `reference::TransposedGeom`); and the direct weight gradient (`conv_weight_grad_with`,
//! every instruction set) against the f64 loops and the im2col path.

use proptest::prelude::*;
use resflow::tensor::kernels::conv::{
    ConvGeom, ConvOptions, bias_backward, col2im, conv_backward_input, conv_backward_weight,
    conv_forward, conv_transpose_forward, im2col,
};
use resflow::tensor::kernels::direct_conv::{self, Isa};
use resflow::tensor::kernels::reference::{self, TransposedGeom};

// ---------------------------------------------------------------------------------------------
// helpers

fn lcg_vec(seed: &mut u64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|_| {
            *seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((*seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// max_i |got − want| / (max_i |want| + tiny): a relative error over the whole tensor.
/// Max abs difference over the max magnitude of `want`; infinite if any value is NaN
/// (`f64::max` would silently skip it: an output element never written stays NaN).
fn rel_err(got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len());
    if got.iter().chain(want).any(|v| v.is_nan()) {
        return f64::INFINITY;
    }
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs())) + 1e-300;
    got.iter()
        .zip(want)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()))
        / scale
}

fn to32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}
/// A reference result as an accumulating kernel leaves it: `start + v` when `acc`, else `v`.
fn accumulated(mut v: Vec<f64>, start: &[f64], acc: bool) -> Vec<f64> {
    if acc {
        v.iter_mut().zip(start).for_each(|(a, b)| *a += b);
    }
    v
}

fn to64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

#[derive(Clone, Copy, Debug)]
enum Pool {
    Global,
    Threads(usize),
    /// inside a task of a 2-thread pool (the "nested" path: no parallel GEMMs)
    Nested,
}

fn in_pool<R: Send>(pool: Pool, f: impl FnOnce() -> R + Send) -> R {
    match pool {
        Pool::Global => f(),
        Pool::Threads(t) => rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .unwrap()
            .install(f),
        Pool::Nested => {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(2)
                .build()
                .unwrap();
            pool.install(|| {
                let (r, _) = rayon::join(f, || ());
                r
            })
        }
    }
}

/// Written after the end of each output; a kernel that wrote past its last row would change it.
const GUARD: f32 = -7.25e7;
const GUARD_LEN: usize = 64;

/// The direct forward and input gradient (`direct_conv::conv_forward_with`,
/// `conv_input_grad_with`: stride 1 through the flipped kernel, strided by stride phases) of
/// `g` with every instruction set this CPU runs, against the f64 loops (relative error
/// ≤ 1e-5; outputs start as NaN unless accumulating, so an element never written fails), with
/// bit-identical results across instruction sets (the same FMAs in the same order), and the
/// `GUARD_LEN` floats after each output untouched. Returns the instruction sets checked.
fn every_isa(
    g: &ConvGeom,
    with_bias: bool,
    acc: bool,
    parallel: bool,
    seed: u64,
) -> Result<Vec<Isa>, String> {
    let mut s = seed;
    let x = to64(&to32(&lcg_vec(&mut s, g.x_len())));
    let w = to64(&to32(&lcg_vec(&mut s, g.w_len())));
    let b = to64(&to32(&lcg_vec(&mut s, g.c_out)));
    let dy = to64(&to32(&lcg_vec(&mut s, g.y_len())));
    let y0 = to64(&to32(&lcg_vec(&mut s, g.y_len())));
    let dx0 = to64(&to32(&lcg_vec(&mut s, g.x_len())));
    let bias = with_bias.then_some(&b[..]);
    let y_ref = accumulated(reference::conv_forward(&x, &w, bias, g), &y0, acc);
    let dx_ref = accumulated(reference::conv_backward_input(&dy, &w, g), &dx0, acc);
    let (x32, w32, b32, dy32) = (to32(&x), to32(&w), to32(&b), to32(&dy));
    let start = |init: &[f64], n: usize| {
        let mut v = if acc { to32(init) } else { vec![f32::NAN; n] };
        v.extend([GUARD; GUARD_LEN]);
        v
    };
    let guard_ok = |v: &[f32], n: usize| v[n..].iter().all(|g| g.to_bits() == GUARD.to_bits());
    let isas = direct_conv::supported_isas();
    let mut first: Option<(Isa, Vec<f32>, Vec<f32>)> = None;
    for &isa in &isas {
        let (ny, nx) = (g.y_len(), g.x_len());
        let mut y = start(&y0, ny);
        let b32 = with_bias.then_some(&b32[..]);
        direct_conv::conv_forward_with(isa, &x32, &w32, b32, &mut y[..ny], g, acc, parallel);
        let mut dx = start(&dx0, nx);
        direct_conv::conv_input_grad_with(isa, &dy32, &w32, &mut dx[..nx], g, acc, parallel);
        if !guard_ok(&y, ny) || !guard_ok(&dx, nx) {
            return Err(format!("{isa:?} wrote past the output, {g:?}"));
        }
        let e = [
            rel_err(&to64(&y[..ny]), &y_ref),
            rel_err(&to64(&dx[..nx]), &dx_ref),
        ];
        if e.iter().any(|&v| v > 1e-5) {
            return Err(format!(
                "{isa:?}: rel errors (y, dx) vs f64 {e:?}, {g:?} bias {with_bias} acc {acc}"
            ));
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        match &first {
            None => first = Some((isa, y, dx)),
            Some((i0, y1, dx1)) => {
                if bits(&y) != bits(y1) || bits(&dx) != bits(dx1) {
                    return Err(format!(
                        "{isa:?} and {i0:?} give different bits, {g:?} bias {with_bias} acc {acc}"
                    ));
                }
            }
        }
    }
    Ok(isas)
}

/// The unit roundoff of f32 (round to nearest).
const U32: f64 = 1.0 / (1u64 << 24) as f64;

/// The direct weight gradient (`direct_conv::conv_weight_grad_with`) of `g` with every
/// instruction set this CPU runs, against the f64 loops, entry by entry:
/// `|got − want| ≤ γ(depth) · (Σ_terms |dy·x| + |dw0|)`, `γ(k) = k·u / (1 − k·u)` with `u` the
/// f32 unit roundoff — the classical bound of a recursive f32 sum (Higham, §4.2) for exact
/// f32 inputs, each term added by one fused multiply–add (the product is not rounded apart).
/// Its depth is the longest chain of roundings of one entry: one per vector step of a lane
/// (`N·Do·Ho·⌈Wo/L⌉`, `L` the lanes of the instruction set), the `L` lane sums, one per chunk
/// partial (fewer than the output rows: bounded by the same count) and the accumulation.
/// A missing or wrong term moves an entry by about a term, `Σ|terms| / terms`, tens of times
/// this bound at these sizes. Outputs start as NaN unless accumulating (an entry never
/// written fails), the `GUARD_LEN` floats after `dw` must stay untouched, and the result must
/// be the same bits serial, parallel on 3 threads and parallel on 1 (the chunks come from the
/// geometry, not the pool). Returns the instruction sets checked.
fn weight_grad_every_isa(g: &ConvGeom, acc: bool, seed: u64) -> Result<Vec<Isa>, String> {
    let mut s = seed;
    let x = to64(&to32(&lcg_vec(&mut s, g.x_len())));
    let dy = to64(&to32(&lcg_vec(&mut s, g.y_len())));
    let dw0 = to64(&to32(&lcg_vec(&mut s, g.w_len())));
    let want = accumulated(reference::conv_backward_weight(&x, &dy, g), &dw0, acc);
    let abs = |v: &[f64]| v.iter().map(|a| a.abs()).collect::<Vec<_>>();
    let magnitude = accumulated(
        reference::conv_backward_weight(&abs(&x), &abs(&dy), g),
        &abs(&dw0),
        acc,
    );
    let (x32, dy32) = (to32(&x), to32(&dy));
    let nw = g.w_len();
    let rows = g.batch * g.output[0] * g.output[1];
    let isas = direct_conv::supported_isas();
    for &isa in &isas {
        let lanes = isa.grad_blocking().lanes;
        let depth = (2 * rows * g.output[2].div_ceil(lanes) + lanes + 1) as f64;
        let gamma = depth * U32 / (1.0 - depth * U32);
        let run = |pool: Option<usize>| {
            let mut dw = if acc { to32(&dw0) } else { vec![f32::NAN; nw] };
            dw.extend([GUARD; GUARD_LEN]);
            let mut go = || {
                direct_conv::conv_weight_grad_with(
                    isa,
                    &x32,
                    &dy32,
                    &mut dw[..nw],
                    g,
                    acc,
                    pool.is_some(),
                )
            };
            match pool {
                None => go(),
                Some(t) => in_pool(Pool::Threads(t), go),
            }
            dw
        };
        let dw = run(None);
        if !dw[nw..].iter().all(|v| v.to_bits() == GUARD.to_bits()) {
            return Err(format!("{isa:?} wrote past dw, {g:?}"));
        }
        for (i, ((&got, &w), &m)) in dw.iter().zip(&want).zip(&magnitude).enumerate() {
            let err = (got as f64 - w).abs();
            if err.is_nan() || err > gamma * m {
                return Err(format!(
                    "{isa:?}: dw[{i}] = {got}, f64 {w} (error {err:e} > γ·Σ|terms| = {:e}), \
                     {g:?} acc {acc}",
                    gamma * m
                ));
            }
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for t in [3, 1] {
            if bits(&run(Some(t))) != bits(&dw) {
                return Err(format!(
                    "{isa:?}: parallel on {t} threads differs from serial, {g:?} acc {acc}"
                ));
            }
        }
    }
    Ok(isas)
}

// ---------------------------------------------------------------------------------------------
// strategies

fn geom() -> impl Strategy<Value = ConvGeom> {
    let two_d = (
        (1usize..4, 1usize..5, 1usize..5),
        (1usize..10, 1usize..10),
        (1usize..5, 1usize..5),
        (1usize..4, 1usize..4),
        (0usize..3, 0usize..3),
        (1usize..3, 1usize..3),
    )
        .prop_filter_map(
            "kernel larger than padded input",
            |((n, ci, co), (h, w), (kh, kw), (sh, sw), (ph, pw), (dh, dw))| {
                ConvGeom::new_2d(n, ci, co, [h, w], [kh, kw], [sh, sw], [ph, pw], [dh, dw]).ok()
            },
        );
    let three_d = (
        1usize..3,
        1usize..4,
        1usize..4,
        [1usize..6, 1usize..6, 1usize..6],
        [1usize..4, 1usize..4, 1usize..4],
        [1usize..3, 1usize..3, 1usize..3],
        [0usize..2, 0usize..2, 0usize..2],
        [1usize..3, 1usize..2, 1usize..2],
    )
        .prop_filter_map(
            "kernel larger than padded input",
            |(n, ci, co, i, k, s, p, d)| ConvGeom::new(n, ci, co, i, k, s, p, d).ok(),
        );
    // 1×1 stride 1 pad 0 (the no-im2col path), 2-D or 3-D
    let pointwise = (
        1usize..4,
        1usize..6,
        1usize..6,
        1usize..4,
        1usize..8,
        1usize..8,
    )
        .prop_map(|(n, ci, co, d, h, w)| {
            ConvGeom::new(
                n,
                ci,
                co,
                [d, h, w],
                [1, 1, 1],
                [1, 1, 1],
                [0, 0, 0],
                [1, 1, 1],
            )
            .unwrap()
        });
    // C == H == W
    let cube = (1usize..3, 2usize..7, 1usize..4, 1usize..3, 0usize..2).prop_filter_map(
        "kernel too large",
        |(n, c, k, s, p)| {
            ConvGeom::new(
                n,
                c,
                c,
                [1, c, c],
                [1, k, k],
                [1, s, s],
                [0, p, p],
                [1, 1, 1],
            )
            .ok()
        },
    );
    prop_oneof![4 => two_d, 2 => three_d, 1 => pointwise, 1 => cube]
}

/// Default options (small images merged, direct kernel), tiny tiles (tile edges; images
/// never merged, so the per-image tiling is what runs), and random budgets with merging on
/// or off.
fn opts() -> impl Strategy<Value = ConvOptions> {
    prop_oneof![
        Just(ConvOptions::default()),
        (1usize..6, 1usize..14, any::<bool>(), any::<bool>()).prop_map(
            |(min, max, parallel, direct)| ConvOptions {
                scratch_bytes: 1,
                min_tile_cols: min,
                max_tile_cols: max,
                parallel,
                merge_below: 0,
                direct,
            }
        ),
        (1usize..4096, any::<bool>(), any::<bool>(), any::<bool>()).prop_map(
            |(bytes, parallel, merge, direct)| ConvOptions {
                scratch_bytes: bytes,
                min_tile_cols: 1,
                max_tile_cols: usize::MAX,
                parallel,
                merge_below: if merge { usize::MAX } else { 0 },
                direct,
            }
        ),
    ]
}

fn pool() -> impl Strategy<Value = Pool> {
    prop_oneof![3 => Just(Pool::Global), 1 => Just(Pool::Threads(1)), 1 => Just(Pool::Threads(3)), 1 => Just(Pool::Nested)]
}

// ---------------------------------------------------------------------------------------------
// convolution vs naive

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    #[test]
    fn conv_matches_naive_f64(g in geom(), o in opts(), pl in pool(), with_bias: bool, acc: bool, seed: u64) {
        let mut s = seed;
        let x = lcg_vec(&mut s, g.x_len());
        let w = lcg_vec(&mut s, g.w_len());
        let b = lcg_vec(&mut s, g.c_out);
        let dy = lcg_vec(&mut s, g.y_len());
        let dx0 = lcg_vec(&mut s, g.x_len());
        let dw0 = lcg_vec(&mut s, g.w_len());
        let bias = with_bias.then_some(&b[..]);

        let (y, dx, dw) = in_pool(pl, || {
            let mut y = vec![f64::NAN; g.y_len()];
            conv_forward(&x, &w, bias, &mut y, &g, &o);
            let mut dx = if acc { dx0.clone() } else { vec![f64::NAN; g.x_len()] };
            conv_backward_input(&dy, &w, &mut dx, &g, acc, &o);
            let mut dw = if acc { dw0.clone() } else { vec![f64::NAN; g.w_len()] };
            conv_backward_weight(&x, &dy, &mut dw, &g, acc, &o);
            (y, dx, dw)
        });

        let y_ref = reference::conv_forward(&x, &w, bias, &g);
        let dx_ref = accumulated(reference::conv_backward_input(&dy, &w, &g), &dx0, acc);
        let dw_ref = accumulated(reference::conv_backward_weight(&x, &dy, &g), &dw0, acc);
        prop_assert!(rel_err(&y, &y_ref) <= 1e-10, "forward: rel err {:e} for {g:?} {o:?}", rel_err(&y, &y_ref));
        prop_assert!(rel_err(&dx, &dx_ref) <= 1e-10, "input grad: rel err {:e} for {g:?} {o:?}", rel_err(&dx, &dx_ref));
        prop_assert!(rel_err(&dw, &dw_ref) <= 1e-10, "weight grad: rel err {:e} for {g:?} {o:?}", rel_err(&dw, &dw_ref));
    }

    #[test]
    fn conv_matches_naive_f32(g in geom(), o in opts(), pl in pool(), with_bias: bool, seed: u64) {
        let mut s = seed;
        // exact f32 inputs; the reference sees the same values in f64
        let x = to64(&to32(&lcg_vec(&mut s, g.x_len())));
        let w = to64(&to32(&lcg_vec(&mut s, g.w_len())));
        let b = to64(&to32(&lcg_vec(&mut s, g.c_out)));
        let dy = to64(&to32(&lcg_vec(&mut s, g.y_len())));
        let bias = with_bias.then_some(&b[..]);
        let b32 = to32(&b);
        let (y, dx, dw) = in_pool(pl, || {
            let mut y = vec![0.0f32; g.y_len()];
            conv_forward(&to32(&x), &to32(&w), with_bias.then_some(&b32[..]), &mut y, &g, &o);
            let mut dx = vec![0.0f32; g.x_len()];
            conv_backward_input(&to32(&dy), &to32(&w), &mut dx, &g, false, &o);
            let mut dw = vec![0.0f32; g.w_len()];
            conv_backward_weight(&to32(&x), &to32(&dy), &mut dw, &g, false, &o);
            (to64(&y), to64(&dx), to64(&dw))
        });
        let e = [
            rel_err(&y, &reference::conv_forward(&x, &w, bias, &g)),
            rel_err(&dx, &reference::conv_backward_input(&dy, &w, &g)),
            rel_err(&dw, &reference::conv_backward_weight(&x, &dy, &g)),
        ];
        prop_assert!(e.iter().all(|&v| v <= 1e-4), "f32 rel errors (y, dx, dw) {e:?} for {g:?} {o:?}");
    }

    /// The direct kernel through `conv_forward` / `conv_backward_input` (f32 forward, and the
    /// stride-1 input gradient, which is a forward convolution with the flipped kernel,
    /// accumulating), on geometries the selected instruction set takes (`suits`): 8–24
    /// output channels (full and partial channel blocks), output rows of 16–70 (full 3-vector
    /// blocks, 2+2 splits, masked tails), strides 1–3 (the phase-split rows), dilation,
    /// padding, 2-D and 3-D. Checked against the f64 loops and against the im2col path,
    /// serial and parallel; then the same forward and input gradient with every instruction
    /// set the CPU runs (`every_isa`: f64 reference, identical bits across them, no write
    /// past the output). (On a CPU without SIMD the first half compares im2col with itself.)
    #[test]
    fn direct_conv_matches_naive_f32(
        (n, ci, co) in (1usize..3, 1usize..20, 8usize..25),
        three_d: bool,
        (k, s, p, d) in (1usize..6, 1usize..4, 0usize..4, 1usize..3),
        (h, wo) in (1usize..6, 16usize..70),
        with_bias: bool, parallel: bool, acc: bool, seed: u64,
    ) {
        let w_in = (wo - 1) * s + d * (k - 1) + 1 - 2 * p.min(((wo - 1) * s + d * (k - 1)).div_ceil(2));
        let dims = |v: usize, one: usize| if three_d { v } else { one };
        let g = ConvGeom::new(n, ci, co, [dims(h, 1), h.max(k), w_in], [dims(k.min(3), 1), k, k],
            [dims(s.min(2), 1), s, s], [dims(p.min(1), 0), p.min(k - 1), p], [dims(d, 1), d, d]);
        prop_assume!(g.is_ok());
        let g = g.unwrap();
        prop_assume!(direct_conv::suits(&g));
        let mut sd = seed;
        let x = to64(&to32(&lcg_vec(&mut sd, g.x_len())));
        let w = to64(&to32(&lcg_vec(&mut sd, g.w_len())));
        let b = to64(&to32(&lcg_vec(&mut sd, g.c_out)));
        let dy = to64(&to32(&lcg_vec(&mut sd, g.y_len())));
        let dx0 = to64(&to32(&lcg_vec(&mut sd, g.x_len())));
        let bias = with_bias.then_some(&b[..]);
        let b32 = to32(&b);
        let run = |direct: bool| {
            let o = ConvOptions { direct, parallel, ..ConvOptions::default() };
            let mut y = vec![f32::NAN; g.y_len()];
            conv_forward(&to32(&x), &to32(&w), with_bias.then_some(&b32[..]), &mut y, &g, &o);
            let mut dx = if acc { to32(&dx0) } else { vec![f32::NAN; g.x_len()] };
            conv_backward_input(&to32(&dy), &to32(&w), &mut dx, &g, acc, &o);
            (to64(&y), to64(&dx))
        };
        let (y, dx) = run(true);
        let (y_gemm, dx_gemm) = run(false);
        let y_ref = reference::conv_forward(&x, &w, bias, &g);
        let dx_ref = accumulated(reference::conv_backward_input(&dy, &w, &g), &dx0, acc);
        let e = [rel_err(&y, &y_ref), rel_err(&dx, &dx_ref), rel_err(&y, &y_gemm), rel_err(&dx, &dx_gemm)];
        prop_assert!(e.iter().all(|&v| v <= 1e-5), "rel errors (y, dx vs f64; y, dx vs im2col) {e:?} for {g:?}");
        if let Err(msg) = every_isa(&g, with_bias, acc, parallel, seed) {
            prop_assert!(false, "{}", msg);
        }
    }

    /// The strided input gradient by stride phases (each a stride-1 correlation run by the
    /// direct kernel, then interleaved): 8–24 input channels (the kernel's channel blocks),
    /// any output channels, strides 2–3 on some axes, kernels smaller and larger than the
    /// stride (phases with no taps), dilation, padding, 2-D and 3-D; accumulating or not.
    /// Against the f64 loops and the col2im path.
    #[test]
    fn strided_input_gradient_by_phases_matches_naive_f32(
        (n, ci, co) in (1usize..3, 8usize..25, 1usize..10),
        three_d: bool,
        (k, s, p, d) in (1usize..6, 2usize..4, 0usize..3, 1usize..3),
        (h, w_in) in (1usize..7, 32usize..90),
        acc: bool, parallel: bool, seed: u64,
    ) {
        let dims = |v: usize, one: usize| if three_d { v } else { one };
        let g = ConvGeom::new(n, ci, co, [dims(h + 2, 1), h + k, w_in], [dims(k.min(3), 1), k, k],
            [dims(s, 1), s.min(2), s], [dims(p.min(1), 0), p, p], [dims(1, 1), d, d]);
        prop_assume!(g.is_ok());
        let g = g.unwrap();
        prop_assume!(direct_conv::suits_input_grad(&g));
        let mut sd = seed;
        let w = to64(&to32(&lcg_vec(&mut sd, g.w_len())));
        let dy = to64(&to32(&lcg_vec(&mut sd, g.y_len())));
        let dx0 = to64(&to32(&lcg_vec(&mut sd, g.x_len())));
        let run = |direct: bool| {
            let o = ConvOptions { direct, parallel, ..ConvOptions::default() };
            let mut dx = if acc { to32(&dx0) } else { vec![f32::NAN; g.x_len()] };
            conv_backward_input(&to32(&dy), &to32(&w), &mut dx, &g, acc, &o);
            to64(&dx)
        };
        let (dx, dx_col2im) = (run(true), run(false));
        let dx_ref = accumulated(reference::conv_backward_input(&dy, &w, &g), &dx0, acc);
        let e = [rel_err(&dx, &dx_ref), rel_err(&dx, &dx_col2im)];
        prop_assert!(e.iter().all(|&v| v <= 1e-5), "rel errors (vs f64, vs col2im) {e:?} for {g:?}");
        if let Err(msg) = every_isa(&g, false, acc, parallel, seed) {
            prop_assert!(false, "{}", msg);
        }
    }

    /// The direct kernel with every instruction set the CPU runs (`every_isa`), on any
    /// geometry, also those `suits` leaves to im2col: 1–19 output channels and 1–11 input
    /// channels (blocks of 1 to MR channels, uneven splits), output rows of 1–60 (shorter
    /// than one vector, not a multiple of 4, 8 or 16 lanes), strides 1–3, dilation, padding,
    /// 2-D and 3-D, bias, accumulating, serial and parallel; the strided input gradients by
    /// stride phases whatever the channel counts.
    #[test]
    fn direct_kernel_every_isa_matches_naive_f32(
        (n, ci, co) in (1usize..3, 1usize..12, 1usize..20),
        three_d: bool,
        (k, s, p, d) in (1usize..6, 1usize..4, 0usize..4, 1usize..3),
        (h, wo) in (1usize..5, 1usize..61),
        with_bias: bool, parallel: bool, acc: bool, seed: u64,
    ) {
        let w_in = (wo - 1) * s + d * (k - 1) + 1 - 2 * p.min(((wo - 1) * s + d * (k - 1)).div_ceil(2));
        let dims = |v: usize, one: usize| if three_d { v } else { one };
        let g = ConvGeom::new(n, ci, co, [dims(h, 1), h.max(k), w_in], [dims(k.min(3), 1), k, k],
            [dims(s.min(2), 1), s, s], [dims(p.min(1), 0), p.min(k - 1), p], [dims(d, 1), d, d]);
        prop_assume!(g.is_ok());
        if let Err(msg) = every_isa(&g.unwrap(), with_bias, acc, parallel, seed) {
            prop_assert!(false, "{}", msg);
        }
    }

    /// The direct weight gradient with every instruction set the CPU runs
    /// (`weight_grad_every_isa`: per-entry f32 summation bound against the f64 loops, no write
    /// past `dw`, the same bits serial and parallel), on any geometry, also those
    /// `suits_weight_grad` leaves to im2col: kernels 1, 3, 5, 7 (K columns in blocks of 1 to
    /// 6, uneven splits), 1–9 output channels (blocks of 1 to 6), output rows of 1–60 (shorter
    /// than one vector, not a multiple of 4, 8 or 16 lanes: the masked tail), strides 1–3,
    /// dilation 1–2, padding, 2-D and 3-D, batch 1–2, accumulating or not.
    #[test]
    fn direct_weight_grad_every_isa_matches_naive_f32(
        (n, ci, co) in (1usize..3, 1usize..6, 1usize..10),
        three_d: bool,
        k in prop_oneof![Just(1usize), Just(3), Just(5), Just(7)],
        (s, p, d) in (1usize..4, 0usize..4, 1usize..3),
        (h, wo) in (1usize..5, 1usize..61),
        acc: bool, seed: u64,
    ) {
        let w_in = (wo - 1) * s + d * (k - 1) + 1 - 2 * p.min(((wo - 1) * s + d * (k - 1)).div_ceil(2));
        let dims = |v: usize, one: usize| if three_d { v } else { one };
        let g = ConvGeom::new(n, ci, co, [dims(h, 1), h.max(k), w_in], [dims(k.min(3), 1), k, k],
            [dims(s.min(2), 1), s, s], [dims(p.min(1), 0), p.min(k - 1), p], [dims(d, 1), d, d]);
        prop_assume!(g.is_ok());
        if let Err(msg) = weight_grad_every_isa(&g.unwrap(), acc, seed) {
            prop_assert!(false, "{}", msg);
        }
    }

    /// Transposed convolution vs PyTorch's scatter formula, and its backward (input gradient
    /// = conv of the cotangent, weight gradient = dW with x and dy swapped) vs the naive
    /// gradients of that formula: `gx[xi] += gy[yi]·w[wi]`, `gw[wi] += gy[yi]·x[xi]`.
    #[test]
    fn conv_transpose_matches_naive(n in 1usize..3, cin in 1usize..4, cout in 1usize..4, three_d: bool,
                                    inp in [1usize..5, 1usize..6, 1usize..6], k in [1usize..4, 1usize..4, 1usize..5],
                                    s in [1usize..4, 1usize..4, 1usize..4], p in [0usize..3, 0usize..3, 0usize..3],
                                    opr in [0usize..3, 0usize..3, 0usize..3], d in [1usize..3, 1usize..3, 1usize..3],
                                    with_bias: bool, o in opts(), pl in pool(), seed: u64) {
        let (mut inp, mut k, mut s, mut p, mut d) = (inp, k, s, p, d);
        if !three_d {
            inp[0] = 1; k[0] = 1; s[0] = 1; p[0] = 0; d[0] = 1;
        }
        let op = [opr[0] % s[0].max(d[0]), opr[1] % s[1].max(d[1]), opr[2] % s[2].max(d[2])];
        let Ok(g) = ConvGeom::transposed(n, cin, cout, inp, k, s, p, op, d) else { return Ok(()) };
        let t = TransposedGeom {
            batch: n, c_in: cin, c_out: cout, input: inp, kernel: k, stride: s, padding: p,
            output_padding: op, dilation: d,
        };
        prop_assert_eq!(g.output, inp);
        prop_assert_eq!(g.input, t.output());
        let mut sd = seed;
        let (xlen, wlen, ylen) = t.lens();
        let x = lcg_vec(&mut sd, xlen);
        let w = lcg_vec(&mut sd, wlen);
        let b = lcg_vec(&mut sd, cout);
        let gy = lcg_vec(&mut sd, ylen);
        let bias = with_bias.then_some(&b[..]);
        let y_ref = reference::conv_transpose_forward(&x, &w, bias, &t);
        let gx_ref = reference::conv_transpose_backward_input(&gy, &w, &t);
        let gw_ref = reference::conv_transpose_backward_weight(&x, &gy, &t);
        let (y, gx, gw) = in_pool(pl, || {
            let mut y = vec![f64::NAN; ylen];
            conv_transpose_forward(&x, &w, bias, &mut y, &g, &o);
            let mut gx = vec![0.0; x.len()];
            conv_forward(&gy, &w, None, &mut gx, &g, &o);
            let mut gw = vec![0.0; w.len()];
            conv_backward_weight(&gy, &x, &mut gw, &g, false, &o);
            (y, gx, gw)
        });
        prop_assert!(rel_err(&y, &y_ref) <= 1e-10, "transposed forward: {:e} {g:?}", rel_err(&y, &y_ref));
        prop_assert!(rel_err(&gx, &gx_ref) <= 1e-10, "transposed grad_x: {:e} {g:?}", rel_err(&gx, &gx_ref));
        prop_assert!(rel_err(&gw, &gw_ref) <= 1e-10, "transposed grad_w: {:e} {g:?}", rel_err(&gw, &gw_ref));
    }
}

// ---------------------------------------------------------------------------------------------
// adjointness (f64)

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn conv_input_gradient_is_the_adjoint(g in geom(), o in opts(), seed: u64) {
        let mut s = seed;
        let x = lcg_vec(&mut s, g.x_len());
        let w = lcg_vec(&mut s, g.w_len());
        let y = lcg_vec(&mut s, g.y_len());
        let mut ax = vec![0.0; g.y_len()];
        conv_forward(&x, &w, None, &mut ax, &g, &o);
        let mut aty = vec![0.0; g.x_len()];
        conv_backward_input(&y, &w, &mut aty, &g, false, &o);
        let (l, r) = (dot(&ax, &y), dot(&x, &aty));
        let scale: f64 = ax.iter().zip(&y).map(|(a, b)| (a * b).abs()).sum::<f64>() + 1e-300;
        prop_assert!((l - r).abs() <= 1e-12 * scale, "⟨Ax,y⟩ = {l}, ⟨x,Aᵀy⟩ = {r}, {g:?}");
        // the transposed convolution is that same adjoint
        let mut t = vec![0.0; g.x_len()];
        conv_transpose_forward(&y, &w, None, &mut t, &g, &o);
        prop_assert_eq!(t, aty);
    }

    #[test]
    fn conv_weight_gradient_is_the_adjoint(g in geom(), o in opts(), seed: u64) {
        let mut s = seed;
        let x = lcg_vec(&mut s, g.x_len());
        let w = lcg_vec(&mut s, g.w_len());
        let y = lcg_vec(&mut s, g.y_len());
        let mut ax = vec![0.0; g.y_len()];
        conv_forward(&x, &w, None, &mut ax, &g, &o);
        let mut dw = vec![0.0; g.w_len()];
        conv_backward_weight(&x, &y, &mut dw, &g, false, &o);
        let (l, r) = (dot(&ax, &y), dot(&w, &dw));
        let scale: f64 = ax.iter().zip(&y).map(|(a, b)| (a * b).abs()).sum::<f64>() + 1e-300;
        prop_assert!((l - r).abs() <= 1e-12 * scale, "⟨A(w)x,y⟩ = {l}, ⟨w,dW⟩ = {r}, {g:?}");
    }

    #[test]
    fn col2im_is_the_adjoint_of_im2col(g in geom(), seed: u64) {
        let mut s = seed;
        let xn = lcg_vec(&mut s, g.c_in * g.in_spatial());
        let c = lcg_vec(&mut s, g.col_rows() * g.out_spatial());
        let mut col = vec![f64::NAN; c.len()];
        im2col(&xn, &g, &mut col);
        let mut back = vec![0.0; xn.len()];
        col2im(&c, &g, &mut back);
        let (l, r) = (dot(&col, &c), dot(&xn, &back));
        let scale: f64 = col.iter().zip(&c).map(|(a, b)| (a * b).abs()).sum::<f64>() + 1e-300;
        prop_assert!((l - r).abs() <= 1e-12 * scale, "⟨im2col x, c⟩ = {l}, ⟨x, col2im c⟩ = {r}, {g:?}");
        // and im2col itself against its definition
        let (p, ks) = (g.out_spatial(), g.kernel_spatial());
        let single = ConvGeom { batch: 1, ..g };
        for r_ in 0..g.col_rows() {
            let (ch, kk) = (r_ / ks, r_ % ks);
            let kidx = [kk / (g.kernel[1] * g.kernel[2]), (kk / g.kernel[2]) % g.kernel[1], kk % g.kernel[2]];
            for q in 0..p {
                let o = [q / (g.output[1] * g.output[2]), (q / g.output[2]) % g.output[1], q % g.output[2]];
                let want = reference::tap(&single, o, kidx).map_or(0.0, |i| xn[ch * g.in_spatial() + i]);
                prop_assert_eq!(col[r_ * p + q], want);
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// fixed cases

#[test]
fn bias_gradient_sums_batch_and_positions() {
    let dy: Vec<f64> = (0..2 * 3 * 4).map(|i| i as f64).collect();
    let mut db = vec![10.0; 3];
    bias_backward(&dy, &mut db, 2, 3, 4, false);
    // channel o: Σ_n Σ_q (n·12 + o·4 + q)
    assert_eq!(
        db,
        vec![
            (0..4).map(|q| q + 12 + q).sum::<usize>() as f64,
            (0..4).map(|q| 4 + q + 16 + q).sum::<usize>() as f64,
            (0..4).map(|q| 8 + q + 20 + q).sum::<usize>() as f64
        ]
    );
    bias_backward(&dy, &mut db, 2, 3, 4, true);
    assert_eq!(db[0], 2.0 * 60.0);
}

#[test]
fn output_size_formula_and_misuse() {
    let g = ConvGeom::new(
        1,
        3,
        8,
        [1, 11, 7],
        [1, 3, 3],
        [1, 2, 3],
        [0, 1, 1],
        [1, 1, 2],
    )
    .unwrap();
    // floor((11 + 2 − 2 − 1)/2) + 1 = 6; floor((7 + 2 − 4 − 1)/3) + 1 = 2
    assert_eq!(g.output, [1, 6, 2]);
    assert!(
        ConvGeom::new(
            1,
            3,
            8,
            [1, 2, 2],
            [1, 5, 5],
            [1, 1, 1],
            [0, 1, 1],
            [1, 1, 1]
        )
        .unwrap_err()
        .contains("larger than the padded input")
    );
    assert!(
        ConvGeom::new(
            1,
            3,
            8,
            [1, 4, 4],
            [1, 3, 3],
            [1, 0, 1],
            [0, 0, 0],
            [1, 1, 1]
        )
        .is_err()
    );
    // PSMNet hourglass: transposed 3-D conv k3 s2 p1 op1 doubles each axis
    let t = ConvGeom::transposed(
        1,
        64,
        32,
        [12, 16, 20],
        [3, 3, 3],
        [2, 2, 2],
        [1, 1, 1],
        [1, 1, 1],
        [1, 1, 1],
    )
    .unwrap();
    assert_eq!(
        (t.input, t.output, t.c_in, t.c_out),
        ([24, 32, 40], [12, 16, 20], 32, 64)
    );
    assert!(
        ConvGeom::transposed(
            1,
            4,
            4,
            [5, 5, 5],
            [3, 3, 3],
            [2, 2, 2],
            [1, 1, 1],
            [2, 0, 0],
            [1, 1, 1]
        )
        .is_err()
    );
}

/// A mid-sized case through every pool shape and the default options, so the real tile
/// planner (not the tiny test tiles) and the task splitting are exercised: batch 1 (channel
/// groups for the input gradient, tile splitting for the forward), batch 3 on 2 threads.
#[test]
fn realistic_sizes_all_pools() {
    for &(n, ci, co, h, w, k, st, pd) in &[
        (
            1usize, 16usize, 24usize, 37usize, 53usize, 3usize, 1usize, 1usize,
        ),
        (3, 8, 16, 30, 41, 5, 2, 2),
        (1, 32, 16, 20, 20, 1, 1, 0),
        (2, 12, 8, 64, 70, 7, 2, 3),
    ] {
        let g = ConvGeom::new_2d(n, ci, co, [h, w], [k, k], [st, st], [pd, pd], [1, 1]).unwrap();
        let mut s = 99u64;
        let x = lcg_vec(&mut s, g.x_len());
        let wt = lcg_vec(&mut s, g.w_len());
        let dy = lcg_vec(&mut s, g.y_len());
        let y_ref = reference::conv_forward(&x, &wt, None, &g);
        let dx_ref = reference::conv_backward_input(&dy, &wt, &g);
        let dw_ref = reference::conv_backward_weight(&x, &dy, &g);
        for pl in [
            Pool::Global,
            Pool::Threads(1),
            Pool::Threads(3),
            Pool::Nested,
        ] {
            for o in [
                ConvOptions::default(),
                ConvOptions {
                    scratch_bytes: 8 << 10,
                    ..ConvOptions::default()
                },
            ] {
                let (y, dx, dw) = in_pool(pl, || {
                    let mut y = vec![0.0; g.y_len()];
                    conv_forward(&x, &wt, None, &mut y, &g, &o);
                    let mut dx = vec![0.0; g.x_len()];
                    conv_backward_input(&dy, &wt, &mut dx, &g, false, &o);
                    let mut dw = vec![0.0; g.w_len()];
                    conv_backward_weight(&x, &dy, &mut dw, &g, false, &o);
                    (y, dx, dw)
                });
                assert!(rel_err(&y, &y_ref) < 1e-12, "{g:?} {pl:?}");
                assert!(rel_err(&dx, &dx_ref) < 1e-12, "{g:?} {pl:?}");
                assert!(rel_err(&dw, &dw_ref) < 1e-12, "{g:?} {pl:?}");
            }
        }
    }
}

/// The direct kernel with every instruction set the CPU runs (`every_isa`) on fixed shapes
/// chosen around each lane count (4: NEON / Scalar, 8: AVX2, 16: AVX-512): output rows of
/// `L − 1`, `L + 1`, `3L + 1` (the 2 + 2 split), `4L + 3` outputs; channel counts that are not
/// multiples of the register blocks (MR 8 and 6: 1, 5, 7, 9, 13, 17 channels); strides 1, 2,
/// 3, dilation 2, 3-D; each without and with accumulation, with and without bias, serial and
/// parallel.
#[test]
fn direct_kernel_every_isa_fixed_shapes() {
    let g2 = |ci, co, h, w, k, s, p, d| {
        ConvGeom::new_2d(2, ci, co, [h, w], [k, k], [s, s], [p, p], [d, d]).unwrap()
    };
    let mut shapes = Vec::new();
    // width = output width (k3 p1 s1): around 4, 8 and 16 lanes
    for wo in [3, 5, 7, 9, 13, 15, 17, 19, 25, 35, 49, 51, 67] {
        shapes.push(g2(5, 7, 3, wo, 3, 1, 1, 1));
    }
    // channel counts around the blocks
    for c in [1, 5, 7, 9, 13, 17] {
        shapes.push(g2(c, c, 4, 21, 3, 1, 1, 1));
    }
    // strides 2 and 3 (the phase layout of xp; the strided input gradient by phases),
    // dilation 2, a 7×7 stride-2 stem-like layer
    shapes.push(g2(9, 11, 9, 37, 5, 2, 2, 1));
    shapes.push(g2(13, 6, 8, 31, 3, 3, 1, 1));
    shapes.push(g2(17, 9, 7, 29, 4, 3, 0, 1));
    shapes.push(g2(6, 10, 6, 41, 3, 1, 2, 2));
    shapes.push(g2(9, 5, 6, 33, 3, 2, 2, 2));
    shapes.push(g2(3, 16, 12, 70, 7, 2, 3, 1));
    // 3-D: stride 1 (flipped input gradient) and stride 2 (phases on every axis)
    shapes.push(ConvGeom::new(2, 4, 10, [3, 4, 23], [3; 3], [1; 3], [1; 3], [1; 3]).unwrap());
    shapes.push(ConvGeom::new(1, 9, 5, [5, 6, 35], [3; 3], [2; 3], [1; 3], [1; 3]).unwrap());
    // a transposed-convolution geometry (PSMNet's hourglass k3 s2 p1 op1)
    shapes.push(
        ConvGeom::transposed(1, 12, 9, [3, 4, 13], [3; 3], [2; 3], [1; 3], [1; 3], [1; 3]).unwrap(),
    );
    let mut checked = Vec::new();
    for (i, g) in shapes.iter().enumerate() {
        for acc in [false, true] {
            let (with_bias, parallel) = (i % 2 == 0, (i + usize::from(acc)) % 2 == 0);
            match every_isa(g, with_bias, acc, parallel, 1000 + i as u64) {
                Ok(isas) => checked = isas,
                Err(msg) => panic!("{msg}"),
            }
        }
    }
    eprintln!("direct kernel checked with {checked:?}");
    assert!(checked.contains(&Isa::Scalar));
}

/// `RESFLOW_SIMD` values: a supported name selects it, anything the CPU cannot run (or an
/// unknown name, or nothing) falls back to the best SIMD instruction set, without a panic;
/// the list of supported ones agrees with the CPU's feature flags.
#[test]
fn simd_setting_falls_back_to_what_the_cpu_runs() {
    let best = direct_conv::best_isa();
    assert_eq!(direct_conv::isa_for_setting(None), best);
    assert_eq!(direct_conv::isa_for_setting(Some("")), best);
    assert_eq!(direct_conv::isa_for_setting(Some("auto")), best);
    assert_eq!(direct_conv::isa_for_setting(Some("no-such-isa")), best);
    assert_eq!(
        direct_conv::isa_for_setting(Some(" Scalar ")),
        Some(Isa::Scalar)
    );
    for isa in Isa::ALL {
        assert_eq!(Isa::parse(isa.name()), Some(isa));
        let want = if isa.is_supported() { Some(isa) } else { best };
        assert_eq!(
            direct_conv::isa_for_setting(Some(isa.name())),
            want,
            "{isa:?}"
        );
    }
    let supported = direct_conv::supported_isas();
    assert_eq!(supported.last(), Some(&Isa::Scalar));
    assert!(supported.iter().all(|i| i.is_supported()));
    assert_eq!(best, supported.iter().copied().find(|&i| i != Isa::Scalar));
    assert_eq!(
        direct_conv::available(),
        direct_conv::selected_isa().is_some()
    );
    #[cfg(target_arch = "x86_64")]
    {
        let (avx512, avx2) = (
            std::arch::is_x86_feature_detected!("avx512f"),
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma"),
        );
        assert_eq!(supported.contains(&Isa::Avx512), avx512);
        assert_eq!(supported.contains(&Isa::Avx2), avx2);
        assert!(!supported.contains(&Isa::Neon));
    }
    #[cfg(target_arch = "aarch64")]
    assert!(supported.contains(&Isa::Neon));
    // the lane counts the block layout is built on
    assert_eq!(Isa::Avx512.blocking().lanes, 16);
    assert_eq!(Isa::Avx2.blocking().lanes, 8);
    assert_eq!(Isa::Neon.blocking(), Isa::Scalar.blocking());
}

// ---------------------------------------------------------------------------------------------
// the direct weight gradient

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    /// `conv_backward_weight` on geometries the selected instruction set takes
    /// (`suits_weight_grad`: ≥ 1024 output positions per image, rows of at least one vector):
    /// kernels 3, 5, 7 at strides 1–2, dilation, padding, 1–16 output channels, 2-D and 3-D,
    /// batch 1–2, accumulating or not; the direct path against the f64 loops (the summation
    /// bound of `weight_grad_every_isa` with the lanes of the selected set) and against the
    /// im2col path (both bounds added), serial and parallel. (On a CPU without SIMD the
    /// direct path is not taken and this compares im2col with itself.)
    #[test]
    fn direct_weight_grad_through_conv_matches_im2col(
        (n, ci, co) in (1usize..3, 1usize..5, 1usize..17),
        three_d: bool,
        k in prop_oneof![Just(3usize), Just(5), Just(7)],
        (s, p, d) in (1usize..3, 0usize..4, 1usize..3),
        (h, wo) in (16usize..24, 64usize..100),
        acc: bool, parallel: bool, seed: u64,
    ) {
        let w_in = (wo - 1) * s + d * (k - 1) + 1 - 2 * p.min(((wo - 1) * s + d * (k - 1)).div_ceil(2));
        let h_in = (h - 1) * s + d * (k - 1) + 1 - 2 * p.min(k - 1);
        let g = if three_d {
            ConvGeom::new(n, ci, co, [3, h_in / 2, w_in], [3, k.min(3), k], [1, s, s],
                [1, p.min(k - 1), p], [1, 1, d])
        } else {
            ConvGeom::new_2d(n, ci, co, [h_in, w_in], [k, k], [s, s], [p.min(k - 1), p], [d, d])
        };
        prop_assume!(g.is_ok());
        let g = g.unwrap();
        prop_assume!(direct_conv::suits_weight_grad(&g));
        let mut sd = seed;
        let x = to64(&to32(&lcg_vec(&mut sd, g.x_len())));
        let dy = to64(&to32(&lcg_vec(&mut sd, g.y_len())));
        let dw0 = to64(&to32(&lcg_vec(&mut sd, g.w_len())));
        let run = |direct: bool| {
            let o = ConvOptions { direct, parallel, ..ConvOptions::default() };
            let mut dw = if acc { to32(&dw0) } else { vec![f32::NAN; g.w_len()] };
            conv_backward_weight(&to32(&x), &to32(&dy), &mut dw, &g, acc, &o);
            to64(&dw)
        };
        let (dw, dw_gemm) = (run(true), run(false));
        let want = accumulated(reference::conv_backward_weight(&x, &dy, &g), &dw0, acc);
        let abs = |v: &[f64]| v.iter().map(|a| a.abs()).collect::<Vec<_>>();
        let magnitude = accumulated(reference::conv_backward_weight(&abs(&x), &abs(&dy), &g), &abs(&dw0), acc);
        // direct: as in `weight_grad_every_isa`; im2col: one rounding per position and tile
        // (≤ 2·N·P), lanes of the selected set (4 without SIMD: the most roundings)
        let lanes = direct_conv::selected_isa().map_or(4, |i| i.grad_blocking().lanes);
        let rows = g.batch * g.output[0] * g.output[1];
        let gamma = |depth: usize| depth as f64 * U32 / (1.0 - depth as f64 * U32);
        let g_direct = gamma(2 * rows * g.output[2].div_ceil(lanes) + lanes + 1);
        let g_gemm = gamma(2 * g.batch * g.out_spatial() + 1);
        for i in 0..want.len() {
            let (e_ref, e_gemm) = ((dw[i] - want[i]).abs(), (dw[i] - dw_gemm[i]).abs());
            prop_assert!(e_ref <= g_direct * magnitude[i] && e_gemm <= (g_direct + g_gemm) * magnitude[i],
                "dw[{i}]: direct {}, im2col {}, f64 {} (Σ|terms| {}), {g:?} acc {acc}",
                dw[i], dw_gemm[i], want[i], magnitude[i]);
        }
    }
}

/// The direct weight gradient with every instruction set the CPU runs
/// (`weight_grad_every_isa`) on fixed shapes around each lane count (4: NEON / Scalar, 8:
/// AVX2, 16: AVX-512): output rows of `L − 1`, `L`, `L + 1`, `2L + 3`; output channel counts
/// around the blocks (MR 4 and 6: 1, 3, 5, 7, 9) and K around the 6-column blocks (1×1 on 1,
/// 5, 7 channels, 5×5 on 1); strides 2 and 3, dilation 2, the layers it is meant for scaled
/// down (PoseNet's 7×7 and 5×5 stride 2, the refinement's dilated 3×3 16 → 16 and its 16 → 1
/// head), 3-D, a transposed convolution's geometry (its output cropped below the formula);
/// each without and with accumulation.
#[test]
fn direct_weight_grad_every_isa_fixed_shapes() {
    let g2 = |n, ci, co, h, w, k, s, p, d| {
        ConvGeom::new_2d(n, ci, co, [h, w], [k, k], [s, s], [p, p], [d, d]).unwrap()
    };
    let mut shapes = Vec::new();
    for wo in [3, 4, 5, 7, 8, 9, 11, 15, 16, 17, 19, 35] {
        shapes.push(g2(2, 3, 5, 3, wo, 3, 1, 1, 1));
    }
    for co in [1, 3, 7, 9] {
        shapes.push(g2(1, 2, co, 4, 21, 3, 1, 1, 1));
    }
    for ci in [1, 5, 7] {
        shapes.push(g2(2, ci, 6, 3, 19, 1, 1, 0, 1));
    }
    shapes.push(g2(1, 1, 4, 6, 23, 5, 1, 2, 1));
    shapes.push(g2(2, 6, 16, 20, 70, 7, 2, 3, 1));
    shapes.push(g2(1, 16, 32, 12, 38, 5, 2, 2, 1));
    shapes.push(g2(1, 5, 6, 9, 40, 3, 3, 1, 1));
    shapes.push(g2(2, 16, 16, 12, 37, 3, 1, 2, 2));
    shapes.push(g2(1, 16, 16, 20, 40, 3, 1, 8, 8));
    shapes.push(g2(2, 16, 1, 8, 33, 3, 1, 1, 1));
    shapes.push(ConvGeom::new(2, 3, 5, [4, 5, 23], [3; 3], [1; 3], [1; 3], [1; 3]).unwrap());
    shapes.push(ConvGeom::new(1, 4, 3, [5, 6, 35], [3; 3], [2; 3], [1; 3], [1; 3]).unwrap());
    shapes.push(
        ConvGeom::transposed(1, 6, 5, [3, 4, 13], [3; 3], [2; 3], [1; 3], [1; 3], [1; 3]).unwrap(),
    );
    let mut checked = Vec::new();
    for (i, g) in shapes.iter().enumerate() {
        for acc in [false, true] {
            match weight_grad_every_isa(g, acc, 2000 + i as u64) {
                Ok(isas) => checked = isas,
                Err(msg) => panic!("{msg}"),
            }
        }
    }
    eprintln!("direct weight gradient checked with {checked:?}");
    assert!(checked.contains(&Isa::Scalar));
}

/// The shapes the direct weight gradient is for take it (with the selected instruction set)
/// and those it is not for do not: the refinement's 16 → 16 3×3 at 208×64, PoseNet's first
/// layers at 416×128; not a 1×1, not ResNet's 3×3 256 → 256 at 26×8, not a row shorter than a
/// vector.
#[test]
fn direct_weight_grad_is_chosen_by_shape() {
    let g2 = |ci, co, h, w, k, s, p, d| {
        ConvGeom::new_2d(4, ci, co, [h, w], [k, k], [s, s], [p, p], [d, d]).unwrap()
    };
    for isa in Isa::ALL {
        let lanes = isa.grad_blocking().lanes;
        // the measured win: the refinement's one-channel head
        assert!(direct_conv::suits_weight_grad_for(
            isa,
            &g2(16, 1, 128, 416, 3, 1, 1, 1)
        ));
        // measured slower than im2col: 16–64 output channels
        for g in [
            g2(16, 16, 64, 208, 3, 1, 2, 2),
            g2(6, 16, 128, 416, 7, 2, 3, 1),
            g2(16, 32, 64, 208, 5, 2, 2, 1),
        ] {
            assert!(!direct_conv::suits_weight_grad_for(isa, &g));
        }
        assert!(!direct_conv::suits_weight_grad_for(
            isa,
            &g2(16, 1, 64, 208, 1, 1, 0, 1)
        ));
        assert!(!direct_conv::suits_weight_grad_for(
            isa,
            &g2(256, 1, 8, 26, 3, 1, 1, 1)
        ));
        assert!(!direct_conv::suits_weight_grad_for(
            isa,
            &g2(16, 1, 2048, lanes - 1, 3, 1, 1, 1)
        ));
    }
}

#[test]
#[should_panic(expected = "conv_weight_grad_with: dw has 10 elements, geometry")]
fn direct_weight_grad_rejects_a_wrong_length() {
    let g = ConvGeom::new_2d(1, 2, 3, [5, 9], [3, 3], [1, 1], [1, 1], [1, 1]).unwrap();
    let (x, dy) = (vec![0.0; g.x_len()], vec![0.0; g.y_len()]);
    let mut dw = vec![0.0; 10];
    direct_conv::conv_weight_grad_with(Isa::Scalar, &x, &dy, &mut dw, &g, false, false);
}

#[test]
#[should_panic(expected = "conv_weight_grad_with: output size [1, 9, 9] does not fit geometry")]
fn direct_weight_grad_rejects_an_output_larger_than_the_formula() {
    let g = ConvGeom::new_2d(1, 2, 3, [5, 9], [3, 3], [1, 1], [1, 1], [1, 1]).unwrap();
    let g = ConvGeom {
        output: [1, 9, 9],
        ..g
    };
    let (x, dy) = (vec![0.0; g.x_len()], vec![0.0; g.y_len()]);
    let mut dw = vec![0.0; g.w_len()];
    direct_conv::conv_weight_grad_with(Isa::Scalar, &x, &dy, &mut dw, &g, false, false);
}

#[test]
fn direct_weight_grad_rejects_an_instruction_set_the_cpu_lacks() {
    let Some(&missing) = Isa::ALL.iter().find(|i| !i.is_supported()) else {
        return;
    };
    let g = ConvGeom::new_2d(1, 2, 3, [5, 9], [3, 3], [1, 1], [1, 1], [1, 1]).unwrap();
    let (x, dy) = (vec![0.0; g.x_len()], vec![0.0; g.y_len()]);
    let mut dw = vec![0.0; g.w_len()];
    let r = std::panic::catch_unwind(move || {
        direct_conv::conv_weight_grad_with(missing, &x, &dy, &mut dw, &g, false, false)
    });
    let msg = r.expect_err("must panic");
    let msg = msg
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| msg.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_default();
    assert!(
        msg.contains("conv_weight_grad_with: this CPU cannot run"),
        "{msg}"
    );
}
