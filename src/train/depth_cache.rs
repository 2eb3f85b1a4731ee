//! The frozen stereo network's depths, computed once per frame and kept (issue 15).
//!
//! In phases 1–3 the stereo network is frozen, yet every step needs `D_t` and `D_{t+1}`: two
//! PSMNet forwards per step, most of a phase-1 step at 208×64. [`DepthCache`] keeps the
//! depth of every frame it has computed and serves it again when the same frame comes back
//! (the next epoch, the other pair that shares the frame, the time-reversed pair, the next
//! validation).
//!
//! ## One frame, one forward
//! The unit is a *frame*: one `(I^L, I^R)` stereo image pair of one sample, and its depth
//! `D = B·fx / d` (`(1,1,H,W)`). The stereo network is run on each frame alone (batch 1),
//! cached or not ([`stereo_depths_uncached`] is the same computation without the store).
//! This is what makes the cache exact: the convolution kernels' arithmetic depends on the
//! batch's size and make-up (images with few output positions are merged into one GEMM; the
//! bias is then added last instead of first; tile plans depend on the task count), so the
//! depth of a frame computed inside a batch of 4 differs from the same frame inside a batch
//! of 3 by up to ~1e-3 px of disparity (measured, PSMNet `small()` at 208×64). Computed alone,
//! a frame's depth is a pure function of its two images, `B·fx` and the weights, and a cached
//! depth is bit for bit the depth that would be recomputed. (On the shared 2-core
//! development machine eight batch-1 forwards cost about what two batch-4 forwards cost,
//! PSMNet `small()` at 208×64: 386–395 vs 331–385 ms in one measurement, 639–642 vs
//! 665–705 ms in another under heavier load.)
//!
//! ## The key
//! A frame's key is what the stereo network sees, not where the loader found it:
//! a 128-bit digest of the two images' f32 data (left then right, as given to the network),
//! the image size, and `B·fx` (its f64 bits). So
//! - a stereo-aware horizontal flip (images mirrored, left and right swapped) is a different
//!   frame, a different key;
//! - a time reversal swaps t and t+1 of a pair, and the two frames are found again, swapped;
//! - frame-skip pairs `(t, t+k)`, colour jitter, another resolution or source, a NaN injected
//!   into an image: whatever changes a pixel changes the key;
//! - two pairs sharing a frame (`(t, t+1)` and `(t+1, t+2)` of a sequence) share its entry.
//!
//! The digest ([`super::frozen_cache::Digest128`]) is a non-cryptographic hash with two independent 64-bit
//! multiply-fold lanes; keys are made from non-adversarial data, where a collision has
//! probability ~2^-128 per pair of frames.
//!
//! ## Invalidation
//! A cache belongs to one set of stereo weights: every lookup first computes the fingerprint
//! of the stereo network ([`stereo_fingerprint`]: the digest of every parameter, BatchNorm
//! statistic and counter with its name and shape, and of the network's configuration); when it
//! differs from the cache's, every entry is dropped before anything is served. A cache can
//! therefore never serve depths of other weights, whoever changed them (another checkpoint
//! loaded into the same system, stereo pre-training continued, a test perturbing a weight).
//! The fingerprint costs one pass over the weights per batch (5.2 M parameters for PSMNet
//! `full()`, small against one forward).
//!
//! ## Memory and the cap
//! An entry holds `H·W` f32 plus [`ENTRY_OVERHEAD_BYTES`] of bookkeeping: at 208×64, 53 kB a
//! frame, so 1000 samples × 2 frames ≈ 106 MB (×2 again if flips are on: a flipped frame is
//! another entry); 128×64: 33 kB; 832×256: 852 kB. The cap is the configuration's
//! `stereo_cache_mb` (megabytes, 10^6 bytes; 0 = no cache). When the next entry would pass
//! the cap it is not stored (its depth is still returned): a training epoch visits the same
//! frames in a new order, so the entries already in place are as likely to be used again as
//! the new one, and evicting them (LRU) would serve nothing at all once the set outgrows the
//! cap; keeping the first ones serves about `cap / set size` of the lookups.
//!
//! ## Where it is used
//! [`crate::train::phases::batch_depths`] (training steps of phases 1–3 and their validation)
//! goes through [`stereo_depths`], which uses a cache owned by the calling thread (kept
//! across phases, so phases 2 and 3 reuse what phase 1 computed when the stereo weights are
//! the same). With `use_gt_depth` no stereo network runs and the cache is not touched.
//! `resflow bench` times `phase1_step` / `phase2_step` with a warm cache and
//! `phase1_step_nocache` / `phase2_step_nocache` without one.

use std::cell::RefCell;

use super::frozen_cache::{Digest128, FrozenCache, module_fingerprint, serve_uncached};
use crate::data::loader::BatchTensors;
use crate::models::PsmNet;
use crate::models::system::ResidualFlowSystem;
use crate::tensor::Tensor;

pub use super::frozen_cache::CacheStats;

/// Bytes per megabyte of `stereo_cache_mb` (10^6).
pub const BYTES_PER_MB: usize = 1_000_000;

/// The default `stereo_cache_mb`: every frame of the `demo` (≈ 130 MB with flips) and
/// `cpu-small` (≈ 210 MB) presets' training sets; about 1200 frames at the paper's 832×256.
pub const DEFAULT_STEREO_CACHE_MB: usize = 1024;

/// [`DEFAULT_STEREO_CACHE_MB`], for serde.
pub fn default_stereo_cache_mb() -> usize {
    DEFAULT_STEREO_CACHE_MB
}

/// Bookkeeping counted per entry on top of its `H·W` f32 (the key, the vector header and the
/// hash table's slot, rounded up).
pub const ENTRY_OVERHEAD_BYTES: usize = 96;

/// The fingerprint of a stereo network's weights: the digest of every parameter, float buffer
/// (BatchNorm statistics) and counter, each with its name and shape, in visiting order, and of
/// the network's configuration (`Debug`). Equal fingerprints, equal forward passes in eval
/// mode.
pub fn stereo_fingerprint(stereo: &mut PsmNet<f32>) -> [u64; 2] {
    let config = format!("{:?}", stereo.config);
    module_fingerprint(stereo, 0x5354_4552_454f, &config) // "STEREO"
}

/// The key of one frame: what the stereo network sees (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct FrameKey {
    /// Digest of the left then the right image's f32 data, `(3,H,W)` each.
    pub images: [u64; 2],
    /// H.
    pub height: usize,
    /// W.
    pub width: usize,
    /// `B·fx` of the frame, f64 bits (the depth is `B·fx / d`).
    pub focal_baseline_bits: u64,
}

impl FrameKey {
    /// The key of sample `i` of `(N,3,H,W)` images `left`, `right`.
    pub fn of(left: &Tensor<f32>, right: &Tensor<f32>, i: usize, focal_baseline: f64) -> Self {
        let (h, w) = (left.shape()[2], left.shape()[3]);
        let m = 3 * h * w;
        let mut d = Digest128::new(0x0046_5241_4d45); // "FRAME"
        d.f32s(&left.data()[i * m..(i + 1) * m]);
        d.f32s(&right.data()[i * m..(i + 1) * m]);
        FrameKey {
            images: d.finish(),
            height: h,
            width: w,
            focal_baseline_bits: focal_baseline.to_bits(),
        }
    }
}

/// Depths of one stereo network's frames, at most `cap_bytes` of them (see the module docs):
/// the frozen-value cache ([`FrozenCache`]) with frames as keys and `H·W` depths as values.
pub type DepthCache = FrozenCache<FrameKey, Vec<f32>>;

impl DepthCache {
    /// An empty cache of `mb` megabytes (10^6 bytes), as `stereo_cache_mb`.
    pub fn with_cap_mb(mb: usize) -> Self {
        Self::new(mb.saturating_mul(BYTES_PER_MB))
    }

    /// What one entry of an `H × W` frame counts: `4·H·W + ENTRY_OVERHEAD_BYTES`.
    pub fn entry_bytes(height: usize, width: usize) -> usize {
        4 * height * width + ENTRY_OVERHEAD_BYTES
    }

    /// Depths `(D_t, D_{t+1})`, `(N,1,H,W)`, of a batch's frames by `sys`'s stereo network,
    /// from the cache where it has them; `focal_baseline` is `B·fx` per sample. Bit for bit
    /// [`stereo_depths_uncached`].
    pub fn depths(
        &mut self,
        sys: &mut ResidualFlowSystem,
        t: &BatchTensors,
        focal_baseline: &[f64],
    ) -> (Tensor<f32>, Tensor<f32>) {
        self.check_fingerprint(stereo_fingerprint(&mut sys.stereo));
        let z0 = frames(Some(&mut *self), sys, &t.left_t, &t.right_t, focal_baseline);
        let z1 = frames(Some(self), sys, &t.left_t1, &t.right_t1, focal_baseline);
        (z0, z1)
    }
}

/// The depths `(N,1,H,W)` of `(N,3,H,W)` frames `left`, `right`, each computed alone, through
/// `cache` when there is one.
fn frames(
    cache: Option<&mut DepthCache>,
    sys: &mut ResidualFlowSystem,
    left: &Tensor<f32>,
    right: &Tensor<f32>,
    focal_baseline: &[f64],
) -> Tensor<f32> {
    let (n, h, w) = (left.shape()[0], left.shape()[2], left.shape()[3]);
    check_focal_baseline(focal_baseline, n);
    let compute = |i| frame_depth(sys, left, right, i, focal_baseline[i]);
    let out = match cache {
        Some(c) => c.serve(
            n,
            DepthCache::entry_bytes(h, w),
            |i| FrameKey::of(left, right, i, focal_baseline[i]),
            compute,
        ),
        None => serve_uncached(n, compute),
    };
    Tensor::from_vec(out, &[n, 1, h, w])
}

fn check_focal_baseline(focal_baseline: &[f64], n: usize) {
    assert_eq!(
        focal_baseline.len(),
        n,
        "stereo depths: {} values of B·fx for a batch of {n}",
        focal_baseline.len()
    );
}

/// The depth of sample `i` of `(N,3,H,W)` images, the stereo network run on it alone (eval,
/// no gradient), `H·W` values.
fn frame_depth(
    sys: &mut ResidualFlowSystem,
    left: &Tensor<f32>,
    right: &Tensor<f32>,
    i: usize,
    focal_baseline: f64,
) -> Vec<f32> {
    let s = left.shape();
    let m = s[1] * s[2] * s[3];
    let shape = [1, s[1], s[2], s[3]];
    let l = Tensor::from_vec(left.data()[i * m..(i + 1) * m].to_vec(), &shape);
    let r = Tensor::from_vec(right.data()[i * m..(i + 1) * m].to_vec(), &shape);
    let (_, z) = sys.stereo_depth(&l, &r, &[focal_baseline]);
    z.to_vec()
}

/// Depths `(D_t, D_{t+1})`, `(N,1,H,W)`, of a batch's frames without a cache: the stereo
/// network on each frame alone, as [`DepthCache::depths`] computes a frame it lacks.
pub fn stereo_depths_uncached(
    sys: &mut ResidualFlowSystem,
    t: &BatchTensors,
    focal_baseline: &[f64],
) -> (Tensor<f32>, Tensor<f32>) {
    (
        frames(None, sys, &t.left_t, &t.right_t, focal_baseline),
        frames(None, sys, &t.left_t1, &t.right_t1, focal_baseline),
    )
}

thread_local! {
    static THREAD_CACHE: RefCell<DepthCache> = RefCell::new(DepthCache::new(0));
}

/// Runs `f` with the calling thread's cache (the one [`stereo_depths`] uses).
pub fn with_thread_cache<R>(f: impl FnOnce(&mut DepthCache) -> R) -> R {
    super::frozen_cache::with_local(&THREAD_CACHE, f)
}

/// Depths `(D_t, D_{t+1})` of a batch's frames by `sys`'s stereo network through the calling
/// thread's cache capped at `cap_mb` megabytes (the configuration's `stereo_cache_mb`;
/// 0 = no cache: the thread's entries are dropped and every frame is computed). The same
/// values either way, bit for bit.
pub fn stereo_depths(
    sys: &mut ResidualFlowSystem,
    t: &BatchTensors,
    focal_baseline: &[f64],
    cap_mb: usize,
) -> (Tensor<f32>, Tensor<f32>) {
    let cap = cap_mb.saturating_mul(BYTES_PER_MB);
    if cap == 0 {
        with_thread_cache(|c| c.set_cap_bytes(0));
        return stereo_depths_uncached(sys, t, focal_baseline);
    }
    super::frozen_cache::try_with_local(&THREAD_CACHE, |c| match c {
        Some(c) => {
            c.set_cap_bytes(cap);
            c.depths(sys, t, focal_baseline)
        }
        None => stereo_depths_uncached(sys, t, focal_baseline),
    })
}
