//! Matrix products: `[M,K]·[K,N]`, batched `[B,M,K]·[B,K,N]`, and `[B,M,K]·[K,N]`.

use super::Op;
use crate::tensor::gemm::{MatMut, MatRef, gemm};
use crate::tensor::{Element, Tensor};

/// A recorded matrix product: both operands (each gradient needs the other).
pub(crate) struct MatMulOp<T: Element> {
    a: Tensor<T>,
    b: Tensor<T>,
}

/// `(batch, m, k)` of a 2-d or 3-d operand.
fn bmk(t: &Tensor<impl Element>, op: &str) -> (usize, usize, usize) {
    match t.shape() {
        [m, k] => (1, *m, *k),
        [b, m, k] => (*b, *m, *k),
        s => panic!("{op}: expected a 2-d or 3-d tensor, got shape {s:?}"),
    }
}

/// `c[i] (+)= op(a[i]) · op(b[i])` over a batch, with optional transposes, `b` shared when its
/// batch is 1.
#[allow(clippy::too_many_arguments)]
fn batched<T: Element>(
    c: &mut [T],
    a: &[T],
    b: &[T],
    batch: usize,
    (am, ak, ta): (usize, usize, bool),
    (bk, bn, tb): (usize, usize, bool),
    a_batched: bool,
    b_batched: bool,
    accumulate: bool,
) {
    let m = if ta { ak } else { am };
    let n = if tb { bk } else { bn };
    for i in 0..batch {
        let ai = if a_batched {
            &a[i * am * ak..(i + 1) * am * ak]
        } else {
            a
        };
        let bi = if b_batched {
            &b[i * bk * bn..(i + 1) * bk * bn]
        } else {
            b
        };
        let mut av = MatRef::row_major(ai, am, ak);
        if ta {
            av = av.t();
        }
        let mut bv = MatRef::row_major(bi, bk, bn);
        if tb {
            bv = bv.t();
        }
        let ci = if a_batched || b_batched {
            &mut c[i * m * n..(i + 1) * m * n]
        } else {
            &mut c[..]
        };
        gemm(
            MatMut::row_major(ci, m, n),
            av,
            bv,
            T::one(),
            accumulate || (!a_batched && !b_batched && i > 0),
            true,
        );
    }
}

impl<T: Element> MatMulOp<T> {
    pub(crate) fn backward(self, grad: &Tensor<T>, needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        let (ba, m, k) = bmk(&self.a, "matmul");
        let (bb, _, n) = bmk(&self.b, "matmul");
        let batch = ba.max(bb);
        let g = grad.data();
        let ga = needs[0].then(|| {
            // dA = G · Bᵀ
            let mut out = vec![T::zero(); self.a.numel()];
            batched(
                &mut out,
                g,
                self.b.data(),
                batch,
                (m, n, false),
                (k, n, true),
                true,
                bb > 1,
                false,
            );
            Tensor::from_vec(out, self.a.shape())
        });
        let gb = needs[1].then(|| {
            // dB = Aᵀ · G (summed over the batch when B is shared)
            let mut out = vec![T::zero(); self.b.numel()];
            if bb == batch {
                batched(
                    &mut out,
                    self.a.data(),
                    g,
                    batch,
                    (m, k, true),
                    (m, n, false),
                    true,
                    true,
                    false,
                );
            } else {
                for i in 0..batch {
                    let ai = &self.a.data()[i * m * k..(i + 1) * m * k];
                    let gi = &g[i * m * n..(i + 1) * m * n];
                    gemm(
                        MatMut::row_major(&mut out, k, n),
                        MatRef::row_major(ai, m, k).t(),
                        MatRef::row_major(gi, m, n),
                        T::one(),
                        i > 0,
                        true,
                    );
                }
            }
            Tensor::from_vec(out, self.b.shape())
        });
        vec![ga, gb]
    }
}

impl<T: Element> Tensor<T> {
    /// Matrix product. `[M,K]·[K,N] → [M,N]`, `[B,M,K]·[B,K,N] → [B,M,N]`,
    /// `[B,M,K]·[K,N] → [B,M,N]`.
    pub fn matmul(&self, other: &Tensor<T>) -> Tensor<T> {
        let (ba, m, k) = bmk(self, "matmul");
        let (bb, k2, n) = bmk(other, "matmul");
        assert!(
            k == k2
                && (ba == bb || bb == 1 && other.rank() == 2)
                && !(self.rank() == 2 && other.rank() == 3),
            "matmul: shapes {:?} and {:?} do not multiply",
            self.shape(),
            other.shape()
        );
        let batch = ba.max(bb);
        let mut out = vec![T::zero(); batch * m * n];
        batched(
            &mut out,
            self.data(),
            other.data(),
            batch,
            (m, k, false),
            (k, n, false),
            true,
            bb > 1,
            false,
        );
        let shape = if self.rank() == 3 {
            vec![batch, m, n]
        } else {
            vec![m, n]
        };
        Tensor::from_op(out, shape, &[self, other], || {
            Op::MatMul(MatMulOp {
                a: self.detach(),
                b: other.detach(),
            })
        })
    }
}
