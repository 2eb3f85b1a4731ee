//! One cache of what a frozen network computes (issue 15's mechanism, written once for
//! issue 16): [`super::depth_cache`] keeps the frozen stereo network's depths with it and
//! [`super::pose_cache`] the frozen PoseNet's camera motions.
//!
//! A [`FrozenCache`] maps a key — a 128-bit digest ([`Digest128`]) of everything the value is
//! computed from — to the value, and belongs to one *fingerprint* of the frozen network (its
//! weights and settings, [`module_fingerprint`]). The rules:
//! - **Invalidation.** Before a batch is served, [`FrozenCache::check_fingerprint`] compares
//!   the network's fingerprint with the cache's; when they differ every entry is dropped (and
//!   counted in [`CacheStats::invalidations`] when there were any). A cache never serves the
//!   values of other weights, whoever changed them.
//! - **Exactness.** Each sample is computed alone ([`FrozenCache::serve`] calls the caller's
//!   `compute` once per missing sample), so a served value is bit for bit the one that would be
//!   recomputed; [`serve_uncached`] is the same computation without the store.
//! - **The cap.** Every entry counts a size in bytes given by its owner; an entry that would
//!   pass the cap is not stored (its value is still returned): the entries in place are as
//!   likely to be used again as the new one, and evicting them would serve nothing once the set
//!   outgrows the cap.
//! - **One cache per thread.** The owners keep theirs in a thread-local ([`with_local`]); a
//!   re-entrant call (a rayon task stolen while the cache is in use on this thread) finds it
//!   busy and computes without it ([`try_with_local`]).

use std::borrow::Cow;
use std::cell::RefCell;
use std::collections::HashMap;
use std::hash::Hash;
use std::thread::LocalKey;

use crate::nn::{Module, Visitor};
use crate::tensor::Tensor;

const P0: u64 = 0xa076_1d64_78bd_642f;
const P1: u64 = 0xe703_7ed1_a0b4_28db;
const P2: u64 = 0x8ebc_6af0_9c88_c6e3;
const P3: u64 = 0x5899_65cc_7537_4cc3;

/// `lo ^ hi` of the 128-bit product.
fn fold_mul(a: u64, b: u64) -> u64 {
    let r = (a as u128) * (b as u128);
    (r as u64) ^ ((r >> 64) as u64)
}

/// A 128-bit digest of a word stream: two independent multiply-fold lanes (the second sees
/// every word rotated and with other constants) and the stream length. Fast (a few GB/s) and
/// well mixed, not cryptographic: keys are made from non-adversarial data, where a collision
/// has probability ~2^-128 per pair of inputs.
#[derive(Clone, Debug)]
pub struct Digest128 {
    a: u64,
    b: u64,
    len: u64,
}

impl Digest128 {
    /// A digest of the empty stream in domain `domain` (different domains, different digests
    /// of the same data).
    pub fn new(domain: u64) -> Self {
        Digest128 {
            a: fold_mul(domain ^ P0, P1),
            b: fold_mul(domain.rotate_left(32) ^ P2, P3),
            len: 0,
        }
    }

    /// Adds one 64-bit word.
    #[inline]
    pub fn word(&mut self, w: u64) {
        self.a = fold_mul(self.a ^ w ^ P0, P1);
        self.b = fold_mul(self.b ^ w.rotate_left(23) ^ P2, P3);
        self.len += 1;
    }

    /// Adds the bit patterns of `xs` (their count first), two f32 to a word.
    pub fn f32s(&mut self, xs: &[f32]) {
        self.word(xs.len() as u64);
        let mut pairs = xs.chunks_exact(2);
        for p in &mut pairs {
            self.word(u64::from(p[0].to_bits()) | (u64::from(p[1].to_bits()) << 32));
        }
        if let [x] = pairs.remainder() {
            self.word(u64::from(x.to_bits()));
        }
    }

    /// Adds `bytes` (their count first), eight to a word.
    pub fn bytes(&mut self, bytes: &[u8]) {
        self.word(bytes.len() as u64);
        for c in bytes.chunks(8) {
            let mut w = [0u8; 8];
            w[..c.len()].copy_from_slice(c);
            self.word(u64::from_le_bytes(w));
        }
    }

    /// The 128 bits.
    pub fn finish(&self) -> [u64; 2] {
        let a = fold_mul(self.a ^ self.len ^ P1, self.b ^ P0);
        let b = fold_mul(self.b ^ self.len.rotate_left(32) ^ P3, self.a ^ P2);
        [a, b]
    }
}

/// The fingerprint of a module's state: the digest, in domain `domain`, of `config` and of
/// every parameter, float buffer (BatchNorm statistics) and counter with its name and shape,
/// in visiting order. Equal fingerprints (and equal `config`), equal forward passes in eval
/// mode.
pub fn module_fingerprint(m: &mut impl Module<f32>, domain: u64, config: &str) -> [u64; 2] {
    struct V<'a>(&'a mut Digest128);
    impl V<'_> {
        fn tensor(&mut self, kind: u64, name: &str, t: &Tensor<f32>) {
            self.0.word(kind);
            self.0.bytes(name.as_bytes());
            self.0.word(t.shape().len() as u64);
            for &d in t.shape() {
                self.0.word(d as u64);
            }
            self.0.f32s(t.data());
        }
    }
    impl Visitor<f32> for V<'_> {
        fn param(&mut self, name: &str, t: &mut Tensor<f32>) {
            self.tensor(1, name, t);
        }
        fn buffer(&mut self, name: &str, t: &mut Tensor<f32>) {
            self.tensor(2, name, t);
        }
        fn counter(&mut self, name: &str, c: &mut i64) {
            self.0.word(3);
            self.0.bytes(name.as_bytes());
            self.0.word(*c as u64);
        }
    }
    let mut d = Digest128::new(domain);
    d.bytes(config.as_bytes());
    m.visit("", &mut V(&mut d));
    d.finish()
}

/// What a cache did so far.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CacheStats {
    /// Values served from the cache.
    pub hits: u64,
    /// Values computed (not found).
    pub misses: u64,
    /// Computed values stored.
    pub stored: u64,
    /// Computed values not stored because the cap was reached.
    pub not_stored: u64,
    /// Times the entries were dropped because the frozen network's fingerprint changed.
    pub invalidations: u64,
}

/// Values `V` of one frozen network under keys `K` (128-bit digests of their inputs), at most
/// `cap_bytes` of them as their owner counts them (see the module docs).
pub struct FrozenCache<K, V> {
    cap_bytes: usize,
    bytes: usize,
    weights: Option<[u64; 2]>,
    entries: HashMap<K, V>,
    stats: CacheStats,
}

impl<K, V> std::fmt::Debug for FrozenCache<K, V> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrozenCache")
            .field("cap_bytes", &self.cap_bytes)
            .field("bytes", &self.bytes)
            .field("entries", &self.entries.len())
            .field("stats", &self.stats)
            .finish()
    }
}

impl<K: Eq + Hash, V: Clone> FrozenCache<K, V> {
    /// An empty cache holding at most `cap_bytes` (each entry counted as its owner says).
    pub fn new(cap_bytes: usize) -> Self {
        FrozenCache {
            cap_bytes,
            bytes: 0,
            weights: None,
            entries: HashMap::new(),
            stats: CacheStats::default(),
        }
    }

    /// The cap, bytes.
    pub fn cap_bytes(&self) -> usize {
        self.cap_bytes
    }

    /// Changes the cap; when the entries already pass the new one, they are all dropped.
    pub fn set_cap_bytes(&mut self, cap_bytes: usize) {
        self.cap_bytes = cap_bytes;
        if self.bytes > cap_bytes {
            self.clear();
        }
    }

    /// Bytes held (never more than the cap).
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// Entries held.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether no entry is held.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The counters.
    pub fn stats(&self) -> CacheStats {
        self.stats
    }

    /// The fingerprint of the frozen network the entries belong to (`None` before the first
    /// [`Self::check_fingerprint`]).
    pub fn weights(&self) -> Option<[u64; 2]> {
        self.weights
    }

    /// Drops every entry (the counters stay).
    pub fn clear(&mut self) {
        self.entries = HashMap::new();
        self.bytes = 0;
    }

    /// Makes the cache belong to the network of fingerprint `fp`: when it belonged to another,
    /// every entry is dropped first (an invalidation when there were any).
    pub fn check_fingerprint(&mut self, fp: [u64; 2]) {
        if self.weights != Some(fp) {
            if !self.entries.is_empty() {
                self.stats.invalidations += 1;
            }
            self.clear();
            self.weights = Some(fp);
        }
    }

    /// The value under `key`, or `compute()`'s, stored when its `entry_bytes` still fit under
    /// the cap.
    pub fn get_or_compute(
        &mut self,
        key: K,
        entry_bytes: usize,
        compute: impl FnOnce() -> V,
    ) -> Cow<'_, V> {
        if self.entries.contains_key(&key) {
            self.stats.hits += 1;
            return Cow::Borrowed(&self.entries[&key]);
        }
        self.stats.misses += 1;
        let v = compute();
        if self.bytes + entry_bytes <= self.cap_bytes {
            self.bytes += entry_bytes;
            self.stats.stored += 1;
            Cow::Borrowed(self.entries.entry(key).or_insert(v))
        } else {
            self.stats.not_stored += 1;
            Cow::Owned(v)
        }
    }
}

impl<K: Eq + Hash, V: Clone + AsRef<[f32]>> FrozenCache<K, V> {
    /// The values of samples `0..n` laid end to end, each from the cache under `key(i)` or
    /// computed alone by `compute(i)` (and stored, `entry_bytes` each, while they fit). Bit for
    /// bit [`serve_uncached`] with the same `compute`. Call [`Self::check_fingerprint`] first.
    pub fn serve(
        &mut self,
        n: usize,
        entry_bytes: usize,
        mut key: impl FnMut(usize) -> K,
        mut compute: impl FnMut(usize) -> V,
    ) -> Vec<f32> {
        let mut out = Vec::new();
        for i in 0..n {
            let v = self.get_or_compute(key(i), entry_bytes, || compute(i));
            out.extend_from_slice((*v).as_ref());
        }
        out
    }
}

/// [`FrozenCache::serve`] without a cache: `compute(i)` for `i` in `0..n`, end to end.
pub fn serve_uncached<V: AsRef<[f32]>>(n: usize, compute: impl FnMut(usize) -> V) -> Vec<f32> {
    let mut out = Vec::new();
    for v in (0..n).map(compute) {
        out.extend_from_slice(v.as_ref());
    }
    out
}

/// Runs `f` with the calling thread's cache in `local` (panics if it is in use: for
/// inspecting and resetting it, not from inside a lookup).
pub fn with_local<C: 'static, R>(
    local: &'static LocalKey<RefCell<C>>,
    f: impl FnOnce(&mut C) -> R,
) -> R {
    local.with(|c| f(&mut c.borrow_mut()))
}

/// Runs `f` with the calling thread's cache in `local`, or with `None` when it is already in
/// use further up this thread's stack (a re-entrant call computes without it).
pub fn try_with_local<C: 'static, R>(
    local: &'static LocalKey<RefCell<C>>,
    f: impl FnOnce(Option<&mut C>) -> R,
) -> R {
    local.with(|c| match c.try_borrow_mut() {
        Ok(mut c) => f(Some(&mut c)),
        Err(_) => f(None),
    })
}
