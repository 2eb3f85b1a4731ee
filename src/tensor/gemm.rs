//! The one place that talks to faer: a strided, row-major-friendly GEMM.
//!
//! `C ← α·A·B + (accumulate ? C : 0)` where every matrix is a strided view into a slice.
//! TEMPORARY naive implementation; replaced by the faer-backed kernel.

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
#[derive(Debug)]
pub struct MatMut<'a, T> {
    pub data: &'a mut [T],
    pub rows: usize,
    pub cols: usize,
    pub row_stride: usize,
    pub col_stride: usize,
}

impl<'a, T> MatRef<'a, T> {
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
}

/// Scalars with a GEMM kernel.
pub trait Gemm: Sized + Copy {
    /// `c ← alpha·a·b + (if accumulate { c } else { 0 })`; `parallel` lets the kernel use the
    /// rayon pool (never set it from inside a rayon task).
    fn gemm(
        c: MatMut<'_, Self>,
        a: MatRef<'_, Self>,
        b: MatRef<'_, Self>,
        alpha: Self,
        accumulate: bool,
        parallel: bool,
    );
}

macro_rules! naive_gemm {
    ($t:ty) => {
        impl Gemm for $t {
            fn gemm(
                c: MatMut<'_, Self>,
                a: MatRef<'_, Self>,
                b: MatRef<'_, Self>,
                alpha: Self,
                accumulate: bool,
                _parallel: bool,
            ) {
                assert!(
                    a.cols == b.rows && c.rows == a.rows && c.cols == b.cols,
                    "gemm: shapes {}x{} · {}x{} → {}x{}",
                    a.rows,
                    a.cols,
                    b.rows,
                    b.cols,
                    c.rows,
                    c.cols
                );
                for i in 0..c.rows {
                    for j in 0..c.cols {
                        let mut s: $t = 0.0;
                        for k in 0..a.cols {
                            s += a.data[i * a.row_stride + k * a.col_stride]
                                * b.data[k * b.row_stride + j * b.col_stride];
                        }
                        let o = &mut c.data[i * c.row_stride + j * c.col_stride];
                        *o = if accumulate {
                            *o + alpha * s
                        } else {
                            alpha * s
                        };
                    }
                }
            }
        }
    };
}
naive_gemm!(f32);
naive_gemm!(f64);

/// `c ← alpha·a·b (+ c)`, see [`Gemm::gemm`].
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
