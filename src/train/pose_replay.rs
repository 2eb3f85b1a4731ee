//! Pose replay (`pose_replay_steps`): PoseNet-only steps on pairs seen earlier, towards the
//! camera motion the direct alignment found for them.
//!
//! Why: a phase-1 step costs the stereo depths, the warps at every scale and the direct
//! alignment (`geometry::direct_align`) of each pair; PoseNet's own forward and backward are a
//! few percent of it. PoseNet, regressing the motion from two images, needs many more updates
//! than a CPU budget gives at that price (README, "Getting the camera motion right": even
//! supervised by the true motion, 300 steps leave it predicting the average speed). The
//! alignment's result is the per-pair minimiser of `L_rig` over the pose, so remembering
//! `(I_t, I_{t+1}, refined)` and fitting PoseNet to it between steps amortises that
//! optimisation into the network without labels.
//!
//! The buffer holds PoseNet's input `cat(I_t, I_{t+1})` `(6, H, W)` and the refined pose
//! `[tx, ty, tz, rx, ry, rz]` (target → source) of each pair; when full, the oldest entry is
//! replaced. A replay step draws `n` entries uniformly (seeded), optionally reverses each with
//! probability ½ (frames swapped, target the inverse motion, exact for a rigid scene), and
//! returns the batch.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geometry::{isometry_to_pose_vec, pose_vec_to_isometry};
use crate::tensor::Tensor;

/// The replay's ring buffer of `(PoseNet input, refined pose)` pairs.
pub struct PoseReplay {
    capacity: usize,
    reverse: bool,
    /// `(6, H, W)` per entry, row-major.
    inputs: Vec<Vec<f32>>,
    targets: Vec<[f32; 6]>,
    next: usize,
    hw: Option<(usize, usize)>,
    rng: ChaCha8Rng,
}

impl PoseReplay {
    /// An empty buffer of `capacity` pairs; `reverse` shows half of the drawn pairs reversed;
    /// `seed` fixes the draws.
    pub fn new(capacity: usize, reverse: bool, seed: u64) -> Self {
        assert!(capacity > 0, "PoseReplay::new: capacity must be > 0");
        PoseReplay {
            capacity,
            reverse,
            inputs: Vec::new(),
            targets: Vec::new(),
            next: 0,
            hw: None,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// Pairs held.
    pub fn len(&self) -> usize {
        self.inputs.len()
    }

    /// Whether no pair is held.
    pub fn is_empty(&self) -> bool {
        self.inputs.is_empty()
    }

    /// Remembers a batch: the frames `left_t`, `left_t1` `(N, 3, H, W)` (PoseNet's input is
    /// their concatenation) and `pose` `(N, 6)` (its value is stored; no graph is kept).
    pub fn push(&mut self, left_t: &Tensor<f32>, left_t1: &Tensor<f32>, pose: &Tensor<f32>) {
        let [n, c, h, w] = left_t.dims::<4>("PoseReplay::push");
        assert!(
            c == 3 && left_t1.shape() == left_t.shape(),
            "PoseReplay::push: frames must be two (N, 3, H, W) tensors, got {:?} and {:?}",
            left_t.shape(),
            left_t1.shape()
        );
        assert_eq!(
            pose.shape(),
            &[n, 6],
            "PoseReplay::push: pose must be ({n}, 6), got {:?}",
            pose.shape()
        );
        if let Some(hw) = self.hw {
            assert_eq!(
                hw,
                (h, w),
                "PoseReplay::push: pairs of {h}×{w} after pairs of {}×{}",
                hw.0,
                hw.1
            );
        }
        self.hw = Some((h, w));
        let (a, b, p) = (left_t.data(), left_t1.data(), pose.data());
        let per = 3 * h * w;
        for i in 0..n {
            let mut entry = Vec::with_capacity(2 * per);
            entry.extend_from_slice(&a[i * per..(i + 1) * per]);
            entry.extend_from_slice(&b[i * per..(i + 1) * per]);
            let mut target = [0f32; 6];
            target.copy_from_slice(&p[i * 6..i * 6 + 6]);
            if self.inputs.len() < self.capacity {
                self.inputs.push(entry);
                self.targets.push(target);
            } else {
                self.inputs[self.next] = entry;
                self.targets[self.next] = target;
            }
            self.next = (self.next + 1) % self.capacity;
        }
    }

    /// `n` pairs drawn uniformly with replacement: PoseNet's input `(n, 6, H, W)` and the
    /// target motion `(n, 6)`. Panics when the buffer is empty.
    pub fn sample(&mut self, n: usize) -> (Tensor<f32>, Tensor<f32>) {
        assert!(!self.is_empty(), "PoseReplay::sample: the buffer is empty");
        let (h, w) = self.hw.expect("a non-empty buffer has a size");
        let plane = h * w;
        let mut x = Vec::with_capacity(n * 6 * plane);
        let mut y = Vec::with_capacity(n * 6);
        for _ in 0..n {
            let i = self.rng.gen_range(0..self.inputs.len());
            let reversed = self.reverse && self.rng.gen_bool(0.5);
            let entry = &self.inputs[i];
            let target = self.targets[i];
            if reversed {
                x.extend_from_slice(&entry[3 * plane..]);
                x.extend_from_slice(&entry[..3 * plane]);
                y.extend(reverse_motion(&target));
            } else {
                x.extend_from_slice(entry);
                y.extend(target);
            }
        }
        (
            Tensor::from_vec(x, &[n, 6, h, w]),
            Tensor::from_vec(y, &[n, 6]),
        )
    }
}

/// The motion of the reversed pair: the inverse rigid transform, as a pose vector.
pub fn reverse_motion(pose: &[f32; 6]) -> [f32; 6] {
    let v: [f64; 6] = pose.map(f64::from);
    isometry_to_pose_vec(&pose_vec_to_isometry(&v).inverse()).map(|x| x as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(n: usize, base: f32) -> (Tensor<f32>, Tensor<f32>) {
        let (h, w) = (2, 3);
        let x: Vec<f32> = (0..n * 6 * h * w).map(|i| base + i as f32).collect();
        let p: Vec<f32> = (0..n * 6).map(|i| base + 0.01 * i as f32).collect();
        (
            Tensor::from_vec(x, &[n, 6, h, w]),
            Tensor::from_vec(p, &[n, 6]),
        )
    }

    /// Pushes a `(N, 6, H, W)` pair tensor as its two frames.
    fn push6(r: &mut PoseReplay, x: &Tensor<f32>, p: &Tensor<f32>) {
        let [n, _, h, w] = x.dims::<4>("push6");
        let (d, per) = (x.data(), 3 * h * w);
        let frame = |k: usize| {
            let v: Vec<f32> = (0..n)
                .flat_map(|i| d[(2 * i + k) * per..(2 * i + k + 1) * per].iter().copied())
                .collect();
            Tensor::from_vec(v, &[n, 3, h, w])
        };
        r.push(&frame(0), &frame(1), p);
    }

    #[test]
    fn the_ring_keeps_the_newest_pairs() {
        let mut r = PoseReplay::new(3, false, 1);
        let (x, p) = batch(2, 0.0);
        push6(&mut r, &x, &p);
        let (x, p) = batch(2, 1000.0);
        push6(&mut r, &x, &p);
        assert_eq!(r.len(), 3);
        // slot 0 was overwritten by the second batch's second pair
        let firsts: Vec<f32> = r.inputs.iter().map(|e| e[0]).collect();
        assert_eq!(firsts, vec![1000.0 + 36.0, 36.0, 1000.0]);
        assert_eq!(r.targets[0][0], 1000.0 + 0.06);
    }

    #[test]
    fn a_reversed_pair_swaps_the_frames_and_inverts_the_motion() {
        let mut r = PoseReplay::new(4, true, 7);
        let x = Tensor::from_vec((0..6).map(|c| c as f32).collect(), &[1, 6, 1, 1]);
        let p = Tensor::from_vec(vec![0.1, -0.2, 1.3, 0.01, -0.02, 0.005], &[1, 6]);
        push6(&mut r, &x, &p);
        let (mut saw_fwd, mut saw_rev) = (false, false);
        for _ in 0..20 {
            let (xs, ys) = r.sample(1);
            let (xs, ys) = (xs.to_vec(), ys.to_vec());
            if xs[0] == 0.0 {
                saw_fwd = true;
                assert_eq!(ys, p.to_vec());
            } else {
                saw_rev = true;
                assert_eq!(xs, vec![3.0, 4.0, 5.0, 0.0, 1.0, 2.0]);
                let back = reverse_motion(&[ys[0], ys[1], ys[2], ys[3], ys[4], ys[5]]);
                for (a, b) in back.iter().zip(p.to_vec()) {
                    assert!((a - b).abs() < 1e-5, "{back:?} vs {:?}", p.to_vec());
                }
                assert!(
                    (ys[2] + 1.3).abs() < 0.05,
                    "reversed forward motion goes back"
                );
            }
        }
        assert!(saw_fwd && saw_rev);
    }

    #[test]
    fn the_same_seed_draws_the_same_batches() {
        let (x, p) = batch(5, 0.0);
        let draw = |seed| {
            let mut r = PoseReplay::new(8, true, seed);
            push6(&mut r, &x, &p);
            r.sample(4).0.to_vec()
        };
        assert_eq!(draw(3), draw(3));
    }
}
