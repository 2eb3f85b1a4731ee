//! The one place that talks to faer: a strided GEMM on plain slices.
//!
//! `C ← α·A·B + (accumulate ? C : 0)` where every matrix is a strided view into a slice:
//! element `(i, j)` of a view lives at `data[i·row_stride + j·col_stride]`. Row-major,
//! column-major, transposed and sub-matrix views are all just stride choices, and faer
//! (0.24, `faer::linalg::matmul::matmul`) handles any of them.
//!
//! faer is imported here and nowhere else in the crate.
//!
//! Note on faer 0.24: `MatMut::from_row_major_slice_with_stride_mut` builds the view with the
//! strides swapped (row stride 1, column stride = the given row stride), so this module never
//! uses the slice constructors; it builds every faer view with `from_raw_parts` from the
//! explicit `(row_stride, col_stride)` after checking the bounds itself.
//!
//! Parallelism: `parallel = true` hands faer `Par::rayon(0)` (all threads of the current rayon
//! pool); `false` runs faer sequentially. Never pass `true` from inside a rayon task: the
//! convolution kernels run rayon over (batch × tile) tasks with *sequential* GEMMs inside, and
//! only use a parallel GEMM when there are too few tasks to share out.

use faer::linalg::matmul::matmul;
use faer::{Accum, Par};

/// A read-only strided matrix view: element (i, j) is `data[i * row_stride + j * col_stride]`.
#[derive(Clone, Copy, Debug)]
pub struct MatRef<'a, T> {
    pub data: &'a [T],
    pub rows: usize,
    pub cols: usize,
    pub row_stride: usize,
    pub col_stride: usize,
}

/// A mutable strided matrix view: element (i, j) is `data[i * row_stride + j * col_stride]`.
///
/// The strides must not make two elements share an address (checked by [`gemm`]).
#[derive(Debug)]
pub struct MatMut<'a, T> {
    pub data: &'a mut [T],
    pub rows: usize,
    pub cols: usize,
    pub row_stride: usize,
    pub col_stride: usize,
}

/// A mutable strided matrix view through a raw pointer, for kernels that hand disjoint,
/// interleaved parts of one output buffer to parallel tasks (where `&mut` slices cannot be
/// split safely). Element (i, j) is at `ptr.offset(i * row_stride + j * col_stride)`.
///
/// Only [`Gemm::gemm_raw`] consumes it; building one is safe, using it is not.
#[derive(Clone, Copy, Debug)]
pub struct RawMatMut<T> {
    pub ptr: *mut T,
    pub rows: usize,
    pub cols: usize,
    pub row_stride: isize,
    pub col_stride: isize,
}

// SAFETY: a `RawMatMut` is only an address and a shape; whoever dereferences it (through the
// unsafe `gemm_raw`) promises that concurrent users touch disjoint elements.
unsafe impl<T: Send> Send for RawMatMut<T> {}
unsafe impl<T: Send> Sync for RawMatMut<T> {}

impl<'a, T> MatRef<'a, T> {
    /// A strided view; panics if an element would fall outside `data`.
    pub fn new(
        data: &'a [T],
        rows: usize,
        cols: usize,
        row_stride: usize,
        col_stride: usize,
    ) -> Self {
        check_bounds(
            "MatRef::new",
            data.len(),
            rows,
            cols,
            row_stride,
            col_stride,
        );
        MatRef {
            data,
            rows,
            cols,
            row_stride,
            col_stride,
        }
    }
    /// A contiguous row-major `rows × cols` matrix.
    pub fn row_major(data: &'a [T], rows: usize, cols: usize) -> Self {
        MatRef {
            data,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }
    /// A contiguous column-major `rows × cols` matrix.
    pub fn col_major(data: &'a [T], rows: usize, cols: usize) -> Self {
        MatRef {
            data,
            rows,
            cols,
            row_stride: 1,
            col_stride: rows,
        }
    }
    /// The transpose, as a view (no copy).
    pub fn t(self) -> Self {
        MatRef {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
        }
    }
}

impl<'a, T> MatMut<'a, T> {
    /// A strided view; panics if an element would fall outside `data` or if two elements
    /// would share an address.
    pub fn new(
        data: &'a mut [T],
        rows: usize,
        cols: usize,
        row_stride: usize,
        col_stride: usize,
    ) -> Self {
        check_bounds(
            "MatMut::new",
            data.len(),
            rows,
            cols,
            row_stride,
            col_stride,
        );
        check_no_self_alias("MatMut::new", rows, cols, row_stride, col_stride);
        MatMut {
            data,
            rows,
            cols,
            row_stride,
            col_stride,
        }
    }
    /// A contiguous row-major `rows × cols` matrix.
    pub fn row_major(data: &'a mut [T], rows: usize, cols: usize) -> Self {
        MatMut {
            data,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }
    /// A contiguous column-major `rows × cols` matrix.
    pub fn col_major(data: &'a mut [T], rows: usize, cols: usize) -> Self {
        MatMut {
            data,
            rows,
            cols,
            row_stride: 1,
            col_stride: rows,
        }
    }
    /// The transpose, as a view (no copy).
    pub fn t(self) -> Self {
        MatMut {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
        }
    }
}

/// Panics unless every element `(i, j)`, `i < rows`, `j < cols`, has index
/// `i·rs + j·cs < len`.
#[track_caller]
fn check_bounds(what: &str, len: usize, rows: usize, cols: usize, rs: usize, cs: usize) {
    if rows == 0 || cols == 0 {
        return;
    }
    let last = (rows - 1)
        .checked_mul(rs)
        .and_then(|a| (cols - 1).checked_mul(cs).and_then(|b| a.checked_add(b)));
    assert!(
        matches!(last, Some(l) if l < len),
        "{what}: {rows}x{cols} view with strides ({rs}, {cs}) does not fit in a slice of length {len}"
    );
}

/// Panics if two elements of a `rows × cols` view with strides `(rs, cs)` could share an
/// address. Sufficient test: along the smaller stride the elements are distinct and the
/// whole run fits before the next step of the larger stride.
#[track_caller]
fn check_no_self_alias(what: &str, rows: usize, cols: usize, rs: usize, cs: usize) {
    if rows == 0 || cols == 0 {
        return;
    }
    let mut dims: Vec<(usize, usize)> = [(rs, rows), (cs, cols)]
        .into_iter()
        .filter(|&(_, n)| n > 1)
        .collect();
    dims.sort_unstable();
    let ok = match dims.as_slice() {
        [] => true,
        [(s, _)] => *s >= 1,
        [(s0, n0), (s1, _)] => *s0 >= 1 && *s1 > s0 * (n0 - 1),
        _ => unreachable!(),
    };
    assert!(
        ok,
        "{what}: a mutable {rows}x{cols} view with strides ({rs}, {cs}) would alias itself"
    );
}

#[track_caller]
fn check_shapes(c: (usize, usize), a: (usize, usize), b: (usize, usize)) {
    assert!(
        a.1 == b.0 && c.0 == a.0 && c.1 == b.1,
        "gemm: shapes {}x{} · {}x{} → {}x{}",
        a.0,
        a.1,
        b.0,
        b.1,
        c.0,
        c.1
    );
}

fn par(parallel: bool) -> Par {
    if parallel && rayon::current_num_threads() > 1 {
        Par::rayon(0)
    } else {
        Par::Seq
    }
}

/// Scalars with a GEMM kernel (`f32`, `f64`).
pub trait Gemm: Sized + Copy + Send + Sync {
    /// `c ← alpha·a·b + (if accumulate { c } else { 0 })`, `c: m×n`, `a: m×k`, `b: k×n`, any
    /// strides. With `accumulate = false` the old contents of `c` are never read (NaNs in it
    /// do not leak). `parallel` lets the kernel use the rayon pool (never set it from inside a
    /// rayon task). Panics naming the shapes if they do not agree or a view is out of bounds.
    fn gemm(
        c: MatMut<'_, Self>,
        a: MatRef<'_, Self>,
        b: MatRef<'_, Self>,
        alpha: Self,
        accumulate: bool,
        parallel: bool,
    );

    /// [`Gemm::gemm`] into a raw-pointer view (shapes and the bounds of `a`, `b` checked).
    ///
    /// # Safety
    /// Every element of `c` must lie in one live allocation of `Self`, no two elements of `c`
    /// may share an address, and nothing else may read or write those elements (nor may they
    /// overlap `a` or `b`) for the duration of the call.
    unsafe fn gemm_raw(
        c: RawMatMut<Self>,
        a: MatRef<'_, Self>,
        b: MatRef<'_, Self>,
        alpha: Self,
        accumulate: bool,
        parallel: bool,
    );
}

macro_rules! faer_gemm {
    ($t:ty) => {
        impl Gemm for $t {
            #[track_caller]
            fn gemm(
                c: MatMut<'_, Self>,
                a: MatRef<'_, Self>,
                b: MatRef<'_, Self>,
                alpha: Self,
                accumulate: bool,
                parallel: bool,
            ) {
                check_bounds(
                    "gemm (c)",
                    c.data.len(),
                    c.rows,
                    c.cols,
                    c.row_stride,
                    c.col_stride,
                );
                check_no_self_alias("gemm (c)", c.rows, c.cols, c.row_stride, c.col_stride);
                let raw = RawMatMut {
                    ptr: c.data.as_mut_ptr(),
                    rows: c.rows,
                    cols: c.cols,
                    row_stride: c.row_stride as isize,
                    col_stride: c.col_stride as isize,
                };
                // SAFETY: `c` is an exclusive borrow whose elements are in bounds and distinct
                // (checked above); `a` and `b` are shared borrows, so they cannot overlap it.
                unsafe { Self::gemm_raw(raw, a, b, alpha, accumulate, parallel) }
            }

            #[track_caller]
            unsafe fn gemm_raw(
                c: RawMatMut<Self>,
                a: MatRef<'_, Self>,
                b: MatRef<'_, Self>,
                alpha: Self,
                accumulate: bool,
                parallel: bool,
            ) {
                check_shapes((c.rows, c.cols), (a.rows, a.cols), (b.rows, b.cols));
                check_bounds(
                    "gemm (a)",
                    a.data.len(),
                    a.rows,
                    a.cols,
                    a.row_stride,
                    a.col_stride,
                );
                check_bounds(
                    "gemm (b)",
                    b.data.len(),
                    b.rows,
                    b.cols,
                    b.row_stride,
                    b.col_stride,
                );
                if c.rows == 0 || c.cols == 0 {
                    return;
                }
                if a.cols == 0 {
                    if !accumulate {
                        for i in 0..c.rows {
                            for j in 0..c.cols {
                                // SAFETY: in bounds and exclusive by the caller's promise.
                                unsafe {
                                    *c.ptr.offset(
                                        i as isize * c.row_stride + j as isize * c.col_stride,
                                    ) = 0.0
                                };
                            }
                        }
                    }
                    return;
                }
                let beta = if accumulate {
                    Accum::Add
                } else {
                    Accum::Replace
                };
                // SAFETY: bounds of `a`, `b` checked above; `c` is the caller's promise. The
                // views are built from explicit (row, col) strides, never the slice helpers.
                unsafe {
                    let fa = faer::MatRef::<$t>::from_raw_parts(
                        a.data.as_ptr(),
                        a.rows,
                        a.cols,
                        a.row_stride as isize,
                        a.col_stride as isize,
                    );
                    let fb = faer::MatRef::<$t>::from_raw_parts(
                        b.data.as_ptr(),
                        b.rows,
                        b.cols,
                        b.row_stride as isize,
                        b.col_stride as isize,
                    );
                    let fc = faer::MatMut::<$t>::from_raw_parts_mut(
                        c.ptr,
                        c.rows,
                        c.cols,
                        c.row_stride,
                        c.col_stride,
                    );
                    matmul(fc, beta, fa, fb, alpha, par(parallel));
                }
            }
        }
    };
}
faer_gemm!(f32);
faer_gemm!(f64);

/// `c ← alpha·a·b (+ c)`, see [`Gemm::gemm`].
#[track_caller]
pub fn gemm<T: Gemm>(
    c: MatMut<'_, T>,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    alpha: T,
    accumulate: bool,
    parallel: bool,
) {
    T::gemm(c, a, b, alpha, accumulate, parallel)
}
