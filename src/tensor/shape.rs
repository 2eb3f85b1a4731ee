//! Shape arithmetic: element counts, row-major strides, broadcasting.

/// Number of elements of a shape (1 for a scalar `[]`).
pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// Row-major (C order) strides of a contiguous tensor of `shape`.
pub fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![0; shape.len()];
    let mut acc = 1;
    for i in (0..shape.len()).rev() {
        s[i] = acc;
        acc *= shape[i];
    }
    s
}

/// NumPy broadcasting of two shapes (trailing dimensions aligned; a size-1 dimension stretches).
/// Panics naming `op` and both shapes when they are incompatible.
pub fn broadcast_shapes(op: &str, a: &[usize], b: &[usize]) -> Vec<usize> {
    let n = a.len().max(b.len());
    let mut out = vec![0; n];
    for i in 0..n {
        let da = if i + a.len() >= n {
            a[i + a.len() - n]
        } else {
            1
        };
        let db = if i + b.len() >= n {
            b[i + b.len() - n]
        } else {
            1
        };
        out[i] = if da == db {
            da
        } else if da == 1 {
            db
        } else if db == 1 {
            da
        } else {
            panic!("{op}: shapes {a:?} and {b:?} cannot be broadcast together");
        };
    }
    out
}

/// Strides with which a tensor of `shape` is read when broadcast to `target`
/// (0 on stretched or missing dimensions). `shape` must broadcast to `target`.
pub fn broadcast_strides(shape: &[usize], target: &[usize]) -> Vec<usize> {
    let n = target.len();
    let own = strides(shape);
    let mut s = vec![0; n];
    for i in 0..shape.len() {
        let j = i + n - shape.len();
        if shape[i] != 1 {
            debug_assert_eq!(shape[i], target[j]);
            s[j] = own[i];
        }
    }
    s
}

/// Calls `f(out_index, offset_a, offset_b)` for every element of `shape` in row-major order,
/// where the offsets advance by `sa` and `sb` per dimension. This is the one strided walk
/// behind broadcasting binary ops and axis reductions.
pub fn for_each_offset2(
    shape: &[usize],
    sa: &[usize],
    sb: &[usize],
    mut f: impl FnMut(usize, usize, usize),
) {
    let n = shape.len();
    let total = numel(shape);
    if total == 0 {
        return;
    }
    if n == 0 {
        f(0, 0, 0);
        return;
    }
    let inner = shape[n - 1];
    let (ia, ib) = (sa[n - 1], sb[n - 1]);
    let mut idx = vec![0usize; n];
    let (mut oa, mut ob) = (0usize, 0usize);
    let mut out = 0usize;
    loop {
        for k in 0..inner {
            f(out + k, oa + k * ia, ob + k * ib);
        }
        out += inner;
        if out >= total {
            break;
        }
        // advance the outer counters
        let mut d = n - 1;
        loop {
            if d == 0 {
                return;
            }
            d -= 1;
            idx[d] += 1;
            oa += sa[d];
            ob += sb[d];
            if idx[d] < shape[d] {
                break;
            }
            oa -= sa[d] * shape[d];
            ob -= sb[d] * shape[d];
            idx[d] = 0;
        }
    }
}

/// Normalises a possibly negative axis (`-1` = last) for a tensor of rank `rank`.
pub fn norm_axis(op: &str, axis: isize, rank: usize) -> usize {
    let a = if axis < 0 { axis + rank as isize } else { axis };
    assert!(
        a >= 0 && (a as usize) < rank,
        "{op}: axis {axis} out of range for a rank-{rank} tensor"
    );
    a as usize
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn broadcast_rules() {
        assert_eq!(broadcast_shapes("t", &[2, 1, 4], &[3, 1]), vec![2, 3, 4]);
        assert_eq!(broadcast_strides(&[3, 1], &[2, 3, 4]), vec![0, 1, 0]);
    }
    #[test]
    #[should_panic(expected = "cannot be broadcast")]
    fn broadcast_mismatch_panics() {
        broadcast_shapes("add", &[2, 3], &[4]);
    }
    #[test]
    fn offsets_walk_in_order() {
        let mut seen = vec![];
        for_each_offset2(&[2, 3], &[3, 1], &[0, 1], |o, a, b| seen.push((o, a, b)));
        assert_eq!(
            seen,
            vec![
                (0, 0, 0),
                (1, 1, 1),
                (2, 2, 2),
                (3, 3, 0),
                (4, 4, 1),
                (5, 5, 2)
            ]
        );
    }
}
