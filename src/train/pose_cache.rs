//! The frozen PoseNet's camera motion, computed once per pair (issue 15: a training step that
//! does not recompute what is frozen).
//!
//! In phase 2 (and in phase 3 when `phase3_train_posenet = false`) PoseNet is frozen, yet every
//! step needs the camera motion of its pairs: PoseNet's forward and, with
//! `pose_refine_iterations > 0`, the direct photometric alignment started from it
//! ([`crate::geometry::direct_align`](fn@crate::geometry::direct_align), Gauss–Newton on every level) — about a fifth of a
//! `cpu-small` phase-2 step, nearly all of it the alignment. Neither changes while PoseNet is
//! frozen: the motion of a pair is a pure function of the two left images, the frozen stereo
//! network's depths, K, PoseNet's weights and the refinement's settings. [`PoseCache`] keeps
//! it and serves it again when the same pair comes back (the next epoch, the next
//! validation, phase 3 after phase 2).
//!
//! ## Exact by construction
//! As in [`super::depth_cache`] (both are a [`super::frozen_cache::FrozenCache`]), the unit is one pair computed alone (batch 1): the convolution
//! kernels' arithmetic depends on a batch's size and make-up, so a pair's motion inside a
//! batch of 4 differs from the same pair's inside a batch of 3 in the last bits. Computed alone
//! the motion is a function of the pair only, and a cached motion is bit for bit the one that
//! would be recomputed ([`frozen_poses_uncached`] is the same computation without the store).
//! The frozen path ([`super::phases::batch_pose`] with `frozen = true`) always computes per
//! pair, cache or not; the training path (PoseNet trained, phases 1 and 3) computes on the
//! whole batch, as before.
//!
//! ## The key
//! A pair's key is the 128-bit digest ([`super::frozen_cache::Digest128`]) of what the motion is
//! computed from: `I_t`, `I_{t+1}` (f32 data, left images), `D_t`, `D_{t+1}` and `K`. Whatever
//! changes one of them (a flip, a time reversal, a frame skip, another resolution, another
//! stereo network) changes the key.
//!
//! ## Invalidation
//! Every lookup first computes the fingerprint of PoseNet's weights and configuration and of
//! the settings the motion depends on (the refinement's, its starting point, the seed of the
//! stereo-PnP start) ([`pose_fingerprint`]); when it differs from the cache's, every entry is
//! dropped first. So a cache never serves the motion of other weights — when phase 1 trains
//! PoseNet, or another checkpoint is loaded.
//!
//! ## Memory
//! An entry is six f32 and its key (about 100 bytes with the table's slot); at most
//! [`MAX_ENTRIES`] are kept (≈ 25 MB; the `cpu-small` run holds about 4 000). Past the cap a
//! computed motion is returned and not stored, as the depth cache does.

use std::cell::RefCell;

use super::config::TrainConfig;
use super::frozen_cache::{
    Digest128, FrozenCache, module_fingerprint, serve_uncached, try_with_local, with_local,
};
use crate::models::system::ResidualFlowSystem;
use crate::tensor::Tensor;

/// The most pairs a [`PoseCache`] stores.
pub const MAX_ENTRIES: usize = 1 << 18;

/// What one entry counts: six f32, the key and the table's slot, rounded up.
pub const ENTRY_BYTES: usize = 96;

/// A [`PoseCache`]'s cap, [`MAX_ENTRIES`] entries.
pub const CAP_BYTES: usize = MAX_ENTRIES * ENTRY_BYTES;

/// The key of one pair (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PairKey(pub [u64; 2]);

/// What the camera motion of one pair is computed from, sample `i` of a batch: `left_t`,
/// `left_t1` `(N,3,H,W)`, `depth_t`, `depth_t1` `(N,1,H,W)` metres, `k` `(N,3,3)`.
#[derive(Clone, Copy, Debug)]
pub struct PairInputs<'a> {
    /// `I_t`, `(N,3,H,W)`.
    pub left_t: &'a Tensor<f32>,
    /// `I_{t+1}`, `(N,3,H,W)`.
    pub left_t1: &'a Tensor<f32>,
    /// `D_t`, `(N,1,H,W)`.
    pub depth_t: &'a Tensor<f32>,
    /// `D_{t+1}`, `(N,1,H,W)`.
    pub depth_t1: &'a Tensor<f32>,
    /// `K`, `(N,3,3)`.
    pub k: &'a Tensor<f32>,
}

impl PairInputs<'_> {
    /// Samples in the batch.
    pub fn len(&self) -> usize {
        self.left_t.shape()[0]
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The five inputs, in key order.
    fn all(&self) -> [&Tensor<f32>; 5] {
        [
            self.left_t,
            self.left_t1,
            self.depth_t,
            self.depth_t1,
            self.k,
        ]
    }

    /// The key of sample `i`.
    pub fn key(&self, i: usize) -> PairKey {
        let mut d = Digest128::new(0x0050_4149_52); // "PAIR"
        for x in self.all() {
            let m = x.numel() / x.shape()[0];
            d.word(m as u64);
            d.f32s(&x.data()[i * m..(i + 1) * m]);
        }
        let s = self.left_t.shape();
        d.word(s[2] as u64);
        d.word(s[3] as u64);
        PairKey(d.finish())
    }

    /// `f` of sample `i` alone, as its own batch of one (the inputs narrowed to it, detached).
    pub fn with_sample<R>(&self, i: usize, f: impl FnOnce(&PairInputs<'_>) -> R) -> R {
        let [l0, l1, d0, d1, k] = self.all().map(|x| x.narrow(0, i, 1).detach());
        f(&PairInputs {
            left_t: &l0,
            left_t1: &l1,
            depth_t: &d0,
            depth_t1: &d1,
            k: &k,
        })
    }
}

/// The fingerprint the entries of a cache belong to: PoseNet's weights and configuration
/// ([`module_fingerprint`]) and the settings of the refinement the motion is computed with
/// (iterations, levels, depth cap, starting point, the seed of the stereo-PnP start).
pub fn pose_fingerprint(sys: &mut ResidualFlowSystem, cfg: &TrainConfig) -> [u64; 2] {
    let settings = format!(
        "{:?} {:?} {:?} seed {}",
        sys.posenet.config,
        cfg.pose_refinement(),
        cfg.pose_refine_from,
        cfg.seed
    );
    module_fingerprint(&mut sys.posenet, 0x504f_5345_4e45_54, &settings) // "POSENET"
}

/// Camera motions `[tx, ty, tz, rx, ry, rz]` of the frozen PoseNet (refined when configured),
/// at most [`MAX_ENTRIES`] of them ([`CAP_BYTES`]; see the module docs): the frozen-value
/// cache ([`FrozenCache`]) with pairs as keys.
pub type PoseCache = FrozenCache<PairKey, [f32; 6]>;

/// The motion function of [`PoseCache::poses`]: one pair, a batch of one.
pub type PairMotion<'m> = dyn FnMut(&mut ResidualFlowSystem, &PairInputs<'_>) -> [f32; 6] + 'm;

impl PoseCache {
    /// The motions `(N,6)` of a batch's pairs by `sys`'s frozen PoseNet, from the cache where
    /// it has them; `motion` computes one pair (a batch of one) when it lacks it. Bit for bit
    /// [`frozen_poses_uncached`] with the same `motion`.
    pub fn poses(
        &mut self,
        sys: &mut ResidualFlowSystem,
        pairs: &PairInputs<'_>,
        cfg: &TrainConfig,
        motion: &mut PairMotion<'_>,
    ) -> Tensor<f32> {
        self.check_fingerprint(pose_fingerprint(sys, cfg));
        let out = self.serve(
            pairs.len(),
            ENTRY_BYTES,
            |i| pairs.key(i),
            |i| pairs.with_sample(i, |p| motion(sys, p)),
        );
        Tensor::from_vec(out, &[pairs.len(), 6])
    }
}

/// [`PoseCache::poses`] without a cache: `motion` on each pair alone.
pub fn frozen_poses_uncached(
    sys: &mut ResidualFlowSystem,
    pairs: &PairInputs<'_>,
    motion: &mut PairMotion<'_>,
) -> Tensor<f32> {
    let out = serve_uncached(pairs.len(), |i| pairs.with_sample(i, |p| motion(sys, p)));
    Tensor::from_vec(out, &[pairs.len(), 6])
}

thread_local! {
    static THREAD_CACHE: RefCell<PoseCache> = RefCell::new(PoseCache::new(CAP_BYTES));
}

/// Runs `f` with the calling thread's cache (the one [`frozen_poses`] uses).
pub fn with_thread_cache<R>(f: impl FnOnce(&mut PoseCache) -> R) -> R {
    with_local(&THREAD_CACHE, f)
}

/// The frozen PoseNet's motions `(N,6)` of a batch's pairs, each computed alone, through the
/// calling thread's cache when `cached` (the configuration's `pose_cache`); the same values
/// either way, bit for bit.
pub fn frozen_poses(
    sys: &mut ResidualFlowSystem,
    pairs: &PairInputs<'_>,
    cfg: &TrainConfig,
    cached: bool,
    motion: &mut PairMotion<'_>,
) -> Tensor<f32> {
    if !cached {
        return frozen_poses_uncached(sys, pairs, motion);
    }
    try_with_local(&THREAD_CACHE, |c| match c {
        Some(c) => c.poses(sys, pairs, cfg, motion),
        None => frozen_poses_uncached(sys, pairs, motion),
    })
}
