//! The parallel helpers the slice kernels share (pooling, normalisation, resizing, sampling,
//! padding, softmax): split a `planes × plane` buffer over rayon's threads once the work pays
//! for it ([`PAR_MIN_WORK`]), on the calling thread otherwise. Each plane is written by one
//! task, so the results do not depend on the thread count.

use std::mem::MaybeUninit;

use rayon::prelude::*;

/// Below this many (output) elements of work a kernel runs on the calling thread.
pub const PAR_MIN_WORK: usize = 1 << 14;

/// Runs `f(plane_index, plane)` over `out.chunks_mut(plane)`, in parallel when `work` is large.
pub fn for_each_plane<T: Send>(
    out: &mut [T],
    plane: usize,
    work: usize,
    f: impl Fn(usize, &mut [T]) + Sync + Send,
) {
    if plane == 0 || out.is_empty() {
        return;
    }
    if work >= PAR_MIN_WORK && rayon::current_num_threads() > 1 {
        out.par_chunks_mut(plane)
            .enumerate()
            .for_each(|(i, o)| f(i, o));
    } else {
        out.chunks_mut(plane).enumerate().for_each(|(i, o)| f(i, o));
    }
}

/// `y[i] = per_plane(p)(x[i])` for every `i` of plane `p` (planes of `plane` consecutive
/// values): a new buffer, written once — not zero-filled first (that memset was 2.6 % of
/// the stereo network's forward, in batch norm alone) — planes in parallel for large inputs.
pub fn map_planes<T: Copy + Send + Sync, F: Fn(T) -> T>(
    x: &[T],
    plane: usize,
    per_plane: impl Fn(usize) -> F + Sync + Send,
) -> Vec<T> {
    let mut y: Vec<T> = Vec::with_capacity(x.len());
    if plane == 0 || x.is_empty() {
        return y;
    }
    let dst = &mut y.spare_capacity_mut()[..x.len()];
    let body = |(p, (d, s)): (usize, (&mut [MaybeUninit<T>], &[T]))| {
        let f = per_plane(p);
        for (d, &v) in d.iter_mut().zip(s) {
            d.write(f(v));
        }
    };
    if x.len() >= PAR_MIN_WORK && rayon::current_num_threads() > 1 {
        dst.par_chunks_mut(plane)
            .zip(x.par_chunks(plane))
            .enumerate()
            .for_each(body);
    } else {
        dst.chunks_mut(plane)
            .zip(x.chunks(plane))
            .enumerate()
            .for_each(body);
    }
    // SAFETY: `dst` and `x` have the same length and are cut into the same chunks, paired one
    // to one; `body` writes every element of each `dst` chunk. So all `x.len()` elements of
    // the spare capacity are initialised.
    unsafe { y.set_len(x.len()) };
    y
}
