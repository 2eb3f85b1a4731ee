//! The faer-backed GEMM against a naive triple loop: every layout (row-major, column-major,
//! padded, both strides non-unit, transposed views, offset views), accumulate on/off, alpha,
//! f32 and f64, sequential and parallel, and the misuse panics.

use proptest::prelude::*;
use resflow::tensor::gemm::{MatMut, MatRef, gemm};

/// How a `rows × cols` matrix is laid out in its buffer.
#[derive(Clone, Copy, Debug)]
enum Layout {
    RowMajor {
        pad: usize,
    },
    ColMajor {
        pad: usize,
    },
    /// Both strides non-unit: `(i, j)` at `i·(2·cols + pad) + 2·j` (column stride 2).
    Spread {
        pad: usize,
    },
    /// Row-major storage of the transpose, read through `.t()`.
    TransposedRowMajor {
        pad: usize,
    },
}

fn layout() -> impl Strategy<Value = Layout> {
    prop_oneof![
        (0usize..3).prop_map(|pad| Layout::RowMajor { pad }),
        (0usize..3).prop_map(|pad| Layout::ColMajor { pad }),
        (0usize..3).prop_map(|pad| Layout::Spread { pad }),
        (0usize..3).prop_map(|pad| Layout::TransposedRowMajor { pad }),
    ]
}

/// `(buffer length, row stride, column stride)`, with the buffer starting at `offset`.
fn strides(l: Layout, rows: usize, cols: usize, offset: usize) -> (usize, usize, usize) {
    let (rs, cs, extent) = match l {
        Layout::RowMajor { pad } => (cols + pad, 1, rows * (cols + pad)),
        Layout::ColMajor { pad } => (1, rows + pad, cols * (rows + pad)),
        Layout::Spread { pad } => (2 * cols + pad, 2, rows * (2 * cols + pad)),
        Layout::TransposedRowMajor { pad } => (1, rows + pad, cols * (rows + pad)),
    };
    (offset + extent + 1, rs, cs)
}

/// The view of a `r × cc` matrix; a transposed layout is built as the transpose of its storage.
fn mk_ref<T>(l: Layout, data: &[T], r: usize, cc: usize, rs: usize, cs: usize) -> MatRef<'_, T> {
    match l {
        Layout::TransposedRowMajor { .. } => MatRef::new(data, cc, r, cs, rs).t(),
        _ => MatRef::new(data, r, cc, rs, cs),
    }
}

fn lcg(seed: &mut u64) -> f64 {
    *seed = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((*seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
}

#[allow(clippy::too_many_arguments)]
fn naive(
    a: &[f64],
    ars: usize,
    acs: usize,
    b: &[f64],
    brs: usize,
    bcs: usize,
    m: usize,
    n: usize,
    k: usize,
) -> Vec<f64> {
    let mut c = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            for p in 0..k {
                c[i * n + j] += a[i * ars + p * acs] * b[p * brs + j * bcs];
            }
        }
    }
    c
}

macro_rules! check_case {
    ($t:ty, $tol:expr, $m:expr, $n:expr, $k:expr, $la:expr, $lb:expr, $lc:expr, $off:expr, $alpha:expr, $acc:expr, $par:expr, $seed:expr) => {{
        let (m, n, k, off) = ($m, $n, $k, $off);
        let mut seed: u64 = $seed;
        let (alen, ars, acs) = strides($la, m, k, off);
        let (blen, brs, bcs) = strides($lb, k, n, off);
        let (clen, crs, ccs) = strides($lc, m, n, off);
        let a64: Vec<f64> = (0..alen).map(|_| lcg(&mut seed)).collect();
        let b64: Vec<f64> = (0..blen).map(|_| lcg(&mut seed)).collect();
        let c64: Vec<f64> = (0..clen).map(|_| lcg(&mut seed)).collect();
        let a: Vec<$t> = a64.iter().map(|&v| v as $t).collect();
        let b: Vec<$t> = b64.iter().map(|&v| v as $t).collect();
        let mut c: Vec<$t> = c64.iter().map(|&v| v as $t).collect();
        let c_before = c.clone();
        // the reference sees exactly the rounded inputs
        let a_r: Vec<f64> = a.iter().map(|&v| v as f64).collect();
        let b_r: Vec<f64> = b.iter().map(|&v| v as f64).collect();
        let prod = naive(&a_r[off..], ars, acs, &b_r[off..], brs, bcs, m, n, k);
        let abs = {
            let aa: Vec<f64> = a_r.iter().map(|v| v.abs()).collect();
            let bb: Vec<f64> = b_r.iter().map(|v| v.abs()).collect();
            naive(&aa[off..], ars, acs, &bb[off..], brs, bcs, m, n, k)
        };
        let av = mk_ref($la, &a[off..], m, k, ars, acs);
        let bv = mk_ref($lb, &b[off..], k, n, brs, bcs);
        let cv = match $lc {
            Layout::TransposedRowMajor { .. } => MatMut::new(&mut c[off..], n, m, ccs, crs).t(),
            _ => MatMut::new(&mut c[off..], m, n, crs, ccs),
        };
        let alpha: $t = $alpha as $t;
        gemm(cv, av, bv, alpha, $acc, $par);
        let mut touched = vec![false; clen];
        for i in 0..m {
            for j in 0..n {
                let idx = off + i * crs + j * ccs;
                touched[idx] = true;
                let old = if $acc { c_before[idx] as f64 } else { 0.0 };
                let want = old + (alpha as f64) * prod[i * n + j];
                let scale = old.abs() + (alpha as f64).abs() * abs[i * n + j] + 1e-300;
                let got = c[idx] as f64;
                prop_assert!(
                    (got - want).abs() <= $tol * scale,
                    "c[{i},{j}] = {got}, want {want} (m {m} n {n} k {k}, {:?} {:?} {:?}, off {off}, acc {}, par {})",
                    $la, $lb, $lc, $acc, $par
                );
            }
        }
        for idx in 0..clen {
            if !touched[idx] {
                prop_assert_eq!(c[idx].to_bits(), c_before[idx].to_bits(), "gemm wrote outside its view at {}", idx);
            }
        }
    }};
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    #[test]
    fn gemm_matches_naive_f64(m in 0usize..19, n in 0usize..19, k in 0usize..19,
                              la in layout(), lb in layout(), lc in layout(), off in 0usize..3,
                              alpha in prop_oneof![Just(1.0f64), -2.5f64..2.5], acc: bool, par: bool, seed: u64) {
        check_case!(f64, 1e-13, m, n, k, la, lb, lc, off, alpha, acc, par, seed);
    }

    #[test]
    fn gemm_matches_naive_f32(m in 0usize..19, n in 0usize..19, k in 0usize..19,
                              la in layout(), lb in layout(), lc in layout(), off in 0usize..3,
                              alpha in prop_oneof![Just(1.0f64), -2.5f64..2.5], acc: bool, par: bool, seed: u64) {
        check_case!(f32, 1e-5, m, n, k, la, lb, lc, off, alpha, acc, par, seed);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    /// Sizes past faer's small-matrix path and its parallel threshold.
    #[test]
    fn gemm_large_matches_naive(m in 60usize..160, n in 60usize..160, k in 60usize..160,
                                la in layout(), lb in layout(), lc in layout(),
                                acc: bool, par: bool, f32_: bool, seed: u64) {
        if f32_ {
            check_case!(f32, 1e-5, m, n, k, la, lb, lc, 1, 0.75, acc, par, seed);
        } else {
            check_case!(f64, 1e-13, m, n, k, la, lb, lc, 1, 0.75, acc, par, seed);
        }
    }
}

#[test]
fn gemm_replace_never_reads_c() {
    let a = vec![1.0f64; 6];
    let b = vec![2.0f64; 6];
    let mut c = vec![f64::NAN; 4];
    gemm(
        MatMut::row_major(&mut c, 2, 2),
        MatRef::row_major(&a, 2, 3),
        MatRef::row_major(&b, 3, 2),
        1.0,
        false,
        false,
    );
    assert_eq!(c, vec![6.0; 4]);
    // k = 0: a replace writes zeros, an accumulate leaves c alone
    let mut c = vec![f64::NAN; 4];
    gemm(
        MatMut::row_major(&mut c, 2, 2),
        MatRef::row_major(&[], 2, 0),
        MatRef::row_major(&[], 0, 2),
        1.0,
        false,
        false,
    );
    assert_eq!(c, vec![0.0; 4]);
    let mut c = vec![3.0; 4];
    gemm(
        MatMut::row_major(&mut c, 2, 2),
        MatRef::row_major(&[], 2, 0),
        MatRef::row_major(&[], 0, 2),
        1.0,
        true,
        false,
    );
    assert_eq!(c, vec![3.0; 4]);
}

#[test]
fn gemm_1024_parallel_equals_sequential() {
    let n = 1024;
    let mut seed = 7u64;
    let a: Vec<f32> = (0..n * n).map(|_| lcg(&mut seed) as f32).collect();
    let b: Vec<f32> = (0..n * n).map(|_| lcg(&mut seed) as f32).collect();
    let mut c1 = vec![0.0f32; n * n];
    let mut c2 = vec![0.0f32; n * n];
    gemm(
        MatMut::row_major(&mut c1, n, n),
        MatRef::row_major(&a, n, n),
        MatRef::row_major(&b, n, n),
        1.0,
        false,
        false,
    );
    gemm(
        MatMut::row_major(&mut c2, n, n),
        MatRef::row_major(&a, n, n),
        MatRef::row_major(&b, n, n),
        1.0,
        false,
        true,
    );
    // spot-check against the naive dot product
    for &(i, j) in &[(0, 0), (5, 1000), (1023, 17), (512, 512)] {
        let want: f64 = (0..n)
            .map(|p| a[i * n + p] as f64 * b[p * n + j] as f64)
            .sum();
        assert!((c1[i * n + j] as f64 - want).abs() < 1e-3, "c1[{i},{j}]");
        assert!((c2[i * n + j] as f64 - want).abs() < 1e-3, "c2[{i},{j}]");
    }
    let maxdiff = c1
        .iter()
        .zip(&c2)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(
        maxdiff < 1e-3,
        "parallel and sequential differ by {maxdiff}"
    );
}

#[test]
#[should_panic(expected = "gemm: shapes 2x3 · 2x2 → 2x2")]
fn gemm_shape_mismatch_panics() {
    let mut c = vec![0.0f64; 4];
    gemm(
        MatMut::row_major(&mut c, 2, 2),
        MatRef::row_major(&[0.0; 6], 2, 3),
        MatRef::row_major(&[0.0; 4], 2, 2),
        1.0,
        false,
        false,
    );
}

#[test]
#[should_panic(expected = "does not fit")]
fn gemm_out_of_bounds_view_panics() {
    let mut c = vec![0.0f64; 4];
    let a = MatRef {
        data: &[0.0; 5][..],
        rows: 2,
        cols: 3,
        row_stride: 3,
        col_stride: 1,
    };
    gemm(
        MatMut::row_major(&mut c, 2, 2),
        a,
        MatRef::row_major(&[0.0; 6], 3, 2),
        1.0,
        false,
        false,
    );
}

#[test]
#[should_panic(expected = "would alias itself")]
fn gemm_self_aliasing_output_panics() {
    let mut c = [0.0f64; 4];
    let cv = MatMut {
        data: &mut c[..],
        rows: 2,
        cols: 2,
        row_stride: 0,
        col_stride: 1,
    };
    gemm(
        cv,
        MatRef::row_major(&[0.0; 6], 2, 3),
        MatRef::row_major(&[0.0; 6], 3, 2),
        1.0,
        false,
        false,
    );
}
