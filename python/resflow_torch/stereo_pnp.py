"""The crate's stereo visual odometry (`eval::odometry::{lk, stereo_pnp}`) and the stereo-PnP
start of the pose alignment (`train::pnp_start`), in numpy, without OpenCV:

1. Shi-Tomasi points of the left image at t on a grid of 3x3 cells (`select_points`), tracked
   into the left image at t+1 by pyramidal Lucas-Kanade (Scharr gradients, area pyramid,
   7x7 windows, 10 iterations per level) with a forward-backward check of 0.5 px
   (`track_points`);
2. 3D-3D correspondences from D_t and D_t+1, sampled bilinearly in inverse depth, kept in
   [0.5, 60] m (`back_project_matches`);
3. RANSAC over minimal samples of 3 (Umeyama/Kabsch without scale), scored by the symmetric
   reprojection error (MSAC, tau = 1 px), the number of hypotheses adaptive (50..500, 0.999),
   the samples drawn from a ChaCha8 generator seeded exactly as the crate's
   (`rand_chacha::ChaCha8Rng::seed_from_u64`, `rand` 0.8's `gen_range`), so the same
   hypotheses are drawn;
4. Kabsch refit on the inliers, then up to 6 rounds of 5 Gauss-Newton steps on the
   reprojection residuals (Huber at the current threshold) with the adaptive threshold
   min(tau, max(0.01, 3 median e)).

Every default is `StereoPnpConfig::default()`'s. The arithmetic follows the crate's order
(f32 where the crate is f32: luma, Scharr, the pyramid's output; f64 elsewhere; sums in the
crate's sequential order), so the tracks and the correspondences are the crate's; not
bit-identical are the 3x3 SVD (LAPACK vs nalgebra), K's inverse and the crate's quaternion
round trips, differences of the order of 1e-16 that the comparisons of RANSAC see only at
exact ties. `python/tests/test_stereo_pnp.py` measures the agreement.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import numpy as np

MASK64 = (1 << 64) - 1
MASK32 = (1 << 32) - 1
Z_MIN = 1e-3


# --------------------------------------------------------------------------
# rand_chacha 0.3 ChaCha8Rng + rand 0.8 gen_range
# --------------------------------------------------------------------------
def _rotl(v: int, c: int) -> int:
    return ((v << c) & MASK32) | (v >> (32 - c))


def chacha_block(key: Sequence[int], counter: int, stream: int = 0, rounds: int = 8) -> List[int]:
    """One ChaCha block (16 u32 words): constants, the 8 key words, the 64-bit block counter
    and the 64-bit stream id (rand_chacha's layout; the IETF 96-bit nonce variant is the same
    block with counter < 2^32)."""
    s = [0x61707865, 0x3320646E, 0x79622D32, 0x6B206574, *key,
         counter & MASK32, (counter >> 32) & MASK32, stream & MASK32, (stream >> 32) & MASK32]
    x = list(s)

    def qr(a, b, c, d):
        x[a] = (x[a] + x[b]) & MASK32
        x[d] = _rotl(x[d] ^ x[a], 16)
        x[c] = (x[c] + x[d]) & MASK32
        x[b] = _rotl(x[b] ^ x[c], 12)
        x[a] = (x[a] + x[b]) & MASK32
        x[d] = _rotl(x[d] ^ x[a], 8)
        x[c] = (x[c] + x[d]) & MASK32
        x[b] = _rotl(x[b] ^ x[c], 7)

    for _ in range(rounds // 2):
        qr(0, 4, 8, 12); qr(1, 5, 9, 13); qr(2, 6, 10, 14); qr(3, 7, 11, 15)  # noqa: E702
        qr(0, 5, 10, 15); qr(1, 6, 11, 12); qr(2, 7, 8, 13); qr(3, 4, 9, 14)  # noqa: E702
    return [(a + b) & MASK32 for a, b in zip(x, s)]


class ChaCha8Rng:
    """`ChaCha8Rng::seed_from_u64(seed)` (rand_core 0.6: the 32-byte key from a PCG32 stream)
    and the `next_u64` / `gen_range(0..n)` the crate's RANSAC calls."""

    def __init__(self, seed: int):
        state = seed & MASK64
        key = []
        for _ in range(8):
            state = (state * 6364136223846793005 + 11634580027462260723) & MASK64
            xorshifted = (((state >> 18) ^ state) >> 27) & MASK32
            rot = state >> 59
            key.append(((xorshifted >> rot) | (xorshifted << ((32 - rot) & 31))) & MASK32)
        self.key = key
        self.counter = 0
        self.words: List[int] = []
        self.index = 0

    def next_u32(self) -> int:
        if self.index >= len(self.words):
            self.words = chacha_block(self.key, self.counter)
            self.counter += 1
            self.index = 0
        v = self.words[self.index]
        self.index += 1
        return v

    def next_u64(self) -> int:
        lo = self.next_u32()
        return (self.next_u32() << 32) | lo

    def gen_range(self, n: int) -> int:
        """`rng.gen_range(0..n)` for usize (64-bit): Lemire's widening multiply with the
        crate's "conservative" rejection zone `(range << leading_zeros(range)) - 1`."""
        rng = n & MASK64
        zone = ((rng << (64 - rng.bit_length())) & MASK64) - 1
        while True:
            v = self.next_u64()
            m = v * rng
            hi, lo = m >> 64, m & MASK64
            if lo <= zone:
                return hi


# --------------------------------------------------------------------------
# configuration (the crate's defaults)
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class LkConfig:
    levels: int = 4
    window_radius: int = 3
    iterations: int = 10
    epsilon_px: float = 0.01
    min_eigen: float = 1e-6
    max_forward_backward_px: float = 0.5


@dataclass(frozen=True)
class FeatureConfig:
    cell: int = 3
    window_radius: int = 2
    quality: float = 0.01
    min_eigen: float = 1e-6
    border: int = 4


@dataclass(frozen=True)
class PoseRansacConfig:
    max_iterations: int = 500
    min_iterations: int = 50
    confidence: float = 0.999
    inlier_px: float = 1.0
    min_inliers: int = 12
    refine_rounds: int = 6
    gauss_newton_iterations: int = 5
    symmetric: bool = True
    adaptive_threshold: bool = True
    adaptive_factor: float = 3.0
    min_inlier_px: float = 0.01
    seed: int = 0


@dataclass(frozen=True)
class StereoPnpConfig:
    lk: LkConfig = field(default_factory=LkConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    ransac: PoseRansacConfig = field(default_factory=PoseRansacConfig)
    min_depth_m: float = 0.5
    max_depth_m: float = 60.0


class PnpError(ValueError):
    """A fit that failed (too few correspondences or inliers), as the crate's `EvalError`."""


# --------------------------------------------------------------------------
# images: luma, Scharr, the area pyramid
# --------------------------------------------------------------------------
def gray_from_planes(r: np.ndarray, g: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`lk::gray_from_planes` in f32: 0.299 R + 0.587 G + 0.114 B."""
    f = np.float32
    r, g, b = (np.asarray(a, dtype=np.float32) for a in (r, g, b))
    return (f(0.299) * r + f(0.587) * g) + f(0.114) * b


def scharr(img: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """`lk::scharr`: f32 Scharr derivatives / 32, borders clamped."""
    p = np.pad(img.astype(np.float32), 1, mode="edge")
    f = np.float32
    dx = p[:, 2:] - p[:, :-2]          # (H+2, W): at(x+1, yy) - at(x-1, yy), yy = -1..H
    dy = p[2:, :] - p[:-2, :]          # (H, W+2)
    gx = (f(3.0) * dx[:-2] + f(10.0) * dx[1:-1] + f(3.0) * dx[2:]) / f(32.0)
    gy = (f(3.0) * dy[:, :-2] + f(10.0) * dy[:, 1:-1] + f(3.0) * dy[:, 2:]) / f(32.0)
    return gx, gy


def _area_taps(n: int, m: int) -> Tuple[np.ndarray, np.ndarray]:
    """`image::area_weights` as (m, T) index and weight arrays (zero-weight padding)."""
    scale = n / m
    rows = []
    for o in range(m):
        a, b = o * scale, (o + 1) * scale
        taps = []
        for i in range(int(math.floor(a)), min(int(math.ceil(b)), n)):
            lo, hi = max(a, float(i)), min(b, float(i + 1))
            if hi > lo:
                taps.append((i, (hi - lo) / scale))
        rows.append(taps)
    t = max(len(r) for r in rows)
    idx = np.zeros((m, t), dtype=np.int64)
    wt = np.zeros((m, t), dtype=np.float64)
    for o, r in enumerate(rows):
        for k, (i, w) in enumerate(r):
            idx[o, k], wt[o, k] = i, w
    return idx, wt


def resize_area(img: np.ndarray, nw: int, nh: int) -> np.ndarray:
    """`image::resize_area_planar` of one plane: separable box filter, f64 sums in the
    crate's order, f32 out."""
    h, w = img.shape
    ix, wx = _area_taps(w, nw)
    iy, wy = _area_taps(h, nh)
    src = img.astype(np.float64)
    tmp = np.zeros((h, nw))
    for k in range(ix.shape[1]):
        tmp = tmp + wx[:, k][None, :] * src[:, ix[:, k]]
    out = np.zeros((nh, nw))
    for k in range(iy.shape[1]):
        out = out + wy[:, k][:, None] * tmp[iy[:, k], :]
    return out.astype(np.float32)


@dataclass
class PyramidLevel:
    image: np.ndarray     # f32, as the crate's
    grad_x: np.ndarray
    grad_y: np.ndarray

    def __post_init__(self):
        # the f64 widening the sampler reads (exact)
        self.image64, self.gx64, self.gy64 = (a.astype(np.float64) for a in (self.image, self.grad_x, self.grad_y))

    @property
    def width(self) -> int:
        return self.image.shape[1]

    @property
    def height(self) -> int:
        return self.image.shape[0]


def _level(img: np.ndarray) -> PyramidLevel:
    gx, gy = scharr(img)
    return PyramidLevel(img.astype(np.float32), gx, gy)


class LkPyramid:
    """`lk::LkPyramid::new`: level l+1 the area resize of level l to floor(W/2) x floor(H/2),
    while both sides stay >= 8."""

    def __init__(self, gray: np.ndarray, levels: int):
        gray = np.asarray(gray, dtype=np.float32)
        self.levels = [_level(gray)]
        while len(self.levels) < max(levels, 1):
            last = self.levels[-1]
            w, h = last.width // 2, last.height // 2
            if w < 8 or h < 8:
                break
            self.levels.append(_level(resize_area(last.image, w, h)))

    @property
    def width(self) -> int:
        return self.levels[0].width

    @property
    def height(self) -> int:
        return self.levels[0].height


def _min_eigenvalue(a, b, c):
    return 0.5 * (a + c) - np.sqrt(0.25 * (a - c) * (a - c) + b * b)


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """`lk::sample`: bilinear, coordinates clamped to the image, f64 (`img` f64: the f32
    values widened, exactly as the crate's `f64::from`)."""
    h, w = img.shape
    flat = img.reshape(-1)
    x = np.clip(x, 0.0, float(w - 1))
    y = np.clip(y, 0.0, float(h - 1))
    x0, y0 = x.astype(np.int64), y.astype(np.int64)     # floor: x, y >= 0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    r0, r1 = y0 * w, y1 * w
    top = flat[r0 + x0] * (1.0 - fx) + flat[r0 + x1] * fx
    bottom = flat[r1 + x0] * (1.0 - fx) + flat[r1 + x1] * fx
    return top * (1.0 - fy) + bottom * fy


def select_points(pyr: LkPyramid, cfg: FeatureConfig = FeatureConfig(), mask: Optional[np.ndarray] = None
                  ) -> np.ndarray:
    """`lk::select_points`: (P, 2) integer pixel positions [x, y] in raster order of the cells."""
    l0 = pyr.levels[0]
    h, w = l0.image.shape
    r = cfg.window_radius
    border = max(cfg.border, r)
    if w <= 2 * border or h <= 2 * border:
        return np.zeros((0, 2))
    gx, gy = l0.grad_x.astype(np.float64), l0.grad_y.astype(np.float64)
    sums = []
    for v in (gx * gx, gx * gy, gy * gy):
        s = np.zeros((h + 1, w + 1))
        s[1:, 1:] = np.cumsum(np.cumsum(v, axis=1), axis=0)
        sums.append(s)
    n = float((2 * r + 1) ** 2)
    ys, xs = np.mgrid[border:h - border, border:w - border]
    x0, y0, x1, y1 = xs - r, ys - r, xs + r + 1, ys + r + 1
    boxed = [s[y1, x1] - s[y0, x1] - s[y1, x0] + s[y0, x0] for s in sums]
    sc = _min_eigenvalue(boxed[0] / n, boxed[1] / n, boxed[2] / n)
    score = np.full((h, w), -np.inf)
    inner = score[border:h - border, border:w - border]
    inner[...] = sc
    if mask is not None:
        score[~np.asarray(mask, bool).reshape(h, w)] = -np.inf
    finite = score[np.isfinite(score)]
    best = max(0.0, float(finite.max())) if finite.size else 0.0
    threshold = max(cfg.quality * best, cfg.min_eigen)
    cell = max(cfg.cell, 1)
    out = []
    for cy in range(0, h, cell):
        for cx in range(0, w, cell):
            blk = score[cy:cy + cell, cx:cx + cell]
            k = int(np.argmax(blk))
            by, bx = divmod(k, blk.shape[1])
            if blk[by, bx] >= threshold:
                out.append((cx + bx, cy + by))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def _usable_levels(p: LkPyramid, cfg: LkConfig) -> int:
    min_side = 4 * max(cfg.window_radius, 1)
    fit = 0
    for lv in p.levels:
        if min(lv.width, lv.height) >= min_side:
            fit += 1
        else:
            break
    return min(max(fit, 1), max(cfg.levels, 1))


def track_one_way(prev: LkPyramid, nxt: LkPyramid, points: np.ndarray, initial: Optional[np.ndarray],
                  cfg: LkConfig = LkConfig()) -> Tuple[np.ndarray, np.ndarray]:
    """`lk::track_one_way`, all points at once: (positions (P,2), found (P,))."""
    P = points.shape[0]
    levels = min(_usable_levels(prev, cfg), _usable_levels(nxt, cfg))
    init = np.zeros((P, 2)) if initial is None else np.asarray(initial, dtype=np.float64)
    ok = np.isfinite(points).all(1) & np.isfinite(init).all(1)
    w0, h0 = float(prev.width), float(prev.height)
    r = cfg.window_radius
    window = (2 * r + 1) ** 2
    top = prev.levels[levels - 1]
    g = np.stack([init[:, 0] * top.width / w0, init[:, 1] * top.height / h0], 1)
    dxs = np.array([float(dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)])
    dys = np.array([float(dy) for dy in range(-r, r + 1) for dx in range(-r, r + 1)])
    result = np.zeros((P, 2))

    def seq(a):  # the crate's sequential sum over the window, raster order
        return np.cumsum(a, axis=1)[:, -1]

    for lvl in range(levels - 1, -1, -1):
        li, lj = prev.levels[lvl], nxt.levels[lvl]
        w, h = li.width, li.height
        sx, sy = w / w0, h / h0
        px, py = (points[:, 0] + 0.5) * sx - 0.5, (points[:, 1] + 0.5) * sy - 0.5
        inside = lambda x, y: (x >= 0.0) & (x <= w - 1) & (y >= 0.0) & (y <= h - 1)  # noqa: E731
        X, Y = px[:, None] + dxs[None, :], py[:, None] + dys[None, :]      # (P, window)
        tin = inside(X, Y)
        it, ix, iy = _sample(li.image64, X, Y), _sample(li.gx64, X, Y), _sample(li.gy64, X, Y)
        d = np.zeros((P, 2))
        tracked = np.zeros(P, dtype=bool)
        running = ok.copy()
        for _ in range(cfg.iterations):
            a = np.nonzero(running)[0]
            if a.size == 0:
                break
            x = X[a] + g[a, 0:1] + d[a, 0:1]
            y = Y[a] + g[a, 1:2] + d[a, 1:2]
            use = tin[a] & inside(x, y)
            e = it[a] - _sample(lj.image64, x, y)
            ia, ja = ix[a], iy[a]
            terms = np.stack([ia * ia, ia * ja, ja * ja, e * ia, e * ja])
            gxx, gxy, gyy, bx, by = np.cumsum(np.where(use[None], terms, 0.0), axis=2)[:, :, -1]
            used = use.sum(1)
            det = gxx * gyy - gxy * gxy
            with np.errstate(divide="ignore", invalid="ignore"):
                enough = (2 * used >= window) & (det > 0.0) & (
                    _min_eigenvalue(gxx, gxy, gyy) / np.maximum(used, 1) >= cfg.min_eigen)
                ddx = (gyy * bx - gxy * by) / det
                ddy = (gxx * by - gxy * bx) / det
            tracked[a] = enough
            running[a[~enough]] = False
            a, ddx, ddy = a[enough], ddx[enough], ddy[enough]
            d[a, 0] += ddx
            d[a, 1] += ddy
            bad = ~np.isfinite(d[a]).all(1)
            ok[a[bad]] = False
            running[a[bad]] = False
            conv = ~bad & (np.hypot(ddx, ddy) < cfg.epsilon_px)
            running[a[conv]] = False
        if lvl == 0:
            ok &= tracked
        else:
            d[~tracked] = 0.0
        total = g + d
        if lvl == 0:
            q = points + total
            ok &= (q[:, 0] >= 0.0) & (q[:, 0] <= w0 - 1.0) & (q[:, 1] >= 0.0) & (q[:, 1] <= h0 - 1.0)
            result = q
            break
        finer = prev.levels[lvl - 1]
        g = np.stack([total[:, 0] * finer.width / w, total[:, 1] * finer.height / h], 1)
    return result, ok


def track_points(prev: LkPyramid, nxt: LkPyramid, points: np.ndarray, initial: Optional[np.ndarray] = None,
                 cfg: LkConfig = LkConfig()) -> Tuple[np.ndarray, np.ndarray]:
    """`lk::track_points`: forward, backward from minus the forward displacement, kept when the
    point comes back within `max_forward_backward_px`. Returns (from (T,2), to (T,2))."""
    fwd, okf = track_one_way(prev, nxt, points, initial, cfg)
    idx = np.nonzero(okf)[0]
    q = fwd[idx]
    p = points[idx]
    back, okb = track_one_way(nxt, prev, q, p - q, cfg)
    e = np.hypot(back[:, 0] - p[:, 0], back[:, 1] - p[:, 1])
    keep = okb & (e <= cfg.max_forward_backward_px)
    return p[keep], q[keep]


# --------------------------------------------------------------------------
# correspondences
# --------------------------------------------------------------------------
def sample_depth_inverse(depth: np.ndarray, x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """`stereo_pnp::sample_depth_inverse`: z = 1 / sum_k w_k / D_k over the bilinear taps of
    non-zero weight; (z, valid)."""
    h, w = depth.shape
    inside = (x >= 0.0) & (x <= w - 1) & (y >= 0.0) & (y <= h - 1)
    xc, yc = np.where(inside, x, 0.0), np.where(inside, y, 0.0)
    x0, y0 = np.floor(xc).astype(np.int64), np.floor(yc).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    wx, wy = xc - x0, yc - y0
    s = np.zeros(x.shape)
    ok = inside.copy()
    for tx, ty, wt in ((x0, y0, (1.0 - wx) * (1.0 - wy)), (x1, y0, wx * (1.0 - wy)),
                       (x0, y1, (1.0 - wx) * wy), (x1, y1, wx * wy)):
        dv = depth[ty, tx]
        on = wt > 0.0
        good = np.isfinite(dv) & (dv > 0.0)
        ok &= ~on | good
        with np.errstate(divide="ignore", invalid="ignore"):
            s = s + np.where(on & good, wt * (1.0 / dv.astype(np.float64)), 0.0)
    with np.errstate(divide="ignore"):
        return np.where(ok, 1.0 / s, np.nan), ok


def _check_k(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if not (np.isfinite(K).all() and K[2, 0] == 0 and K[2, 1] == 0 and K[2, 2] == 1 and K[1, 0] == 0
            and K[0, 0] > 0 and K[1, 1] > 0):
        raise PnpError(f"intrinsics K: expected [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}")
    return np.linalg.inv(K)


@dataclass
class Correspondences:
    p: np.ndarray      # (n,2) pixels at t
    p_hat: np.ndarray  # (n,2) pixels at t+1
    x_t: np.ndarray    # (n,3) metres, camera t
    x_t1: np.ndarray   # (n,3) metres, camera t+1

    def __len__(self) -> int:
        return self.p.shape[0]

    def subset(self, m: np.ndarray) -> "Correspondences":
        return Correspondences(self.p[m], self.p_hat[m], self.x_t[m], self.x_t1[m])


def back_project_matches(depth_t: np.ndarray, depth_t1: np.ndarray, K: np.ndarray, p: np.ndarray, q: np.ndarray,
                         min_depth_m: float = 0.5, max_depth_m: float = 60.0) -> Correspondences:
    """`stereo_pnp::back_project_matches`, in the order of the matches."""
    k_inv = _check_k(K)
    z0, ok0 = sample_depth_inverse(depth_t, p[:, 0], p[:, 1])
    z1, ok1 = sample_depth_inverse(depth_t1, q[:, 0], q[:, 1])
    keep = ok0 & ok1 & (z0 >= min_depth_m) & (z0 <= max_depth_m) & (z1 >= min_depth_m) & (z1 <= max_depth_m)
    p, q, z0, z1 = p[keep], q[keep], z0[keep], z1[keep]
    hom = lambda a: np.concatenate([a, np.ones((a.shape[0], 1))], 1)  # noqa: E731
    return Correspondences(p, q, z0[:, None] * (hom(p) @ k_inv.T), z1[:, None] * (hom(q) @ k_inv.T))


# --------------------------------------------------------------------------
# rigid motions: (R (3,3), T (3,)) with X_t+1 = R X_t + T
# --------------------------------------------------------------------------
def rigid_transform_3d(src: np.ndarray, dst: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """`stereo_pnp::rigid_transform_3d` (`align::umeyama` without scale)."""
    n = float(src.shape[0])
    mu_x, mu_y = src.sum(0) / n, dst.sum(0) / n
    cov = (dst - mu_y).T @ (src - mu_x) / n
    if not np.isfinite(cov).all():
        raise PnpError("umeyama: non-finite points")
    u, d, vt = np.linalg.svd(cov)
    s = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s[int(np.argmin(d))] = -1.0
    R = u @ np.diag(s) @ vt
    return R, mu_y - R @ mu_x


def _project(K: np.ndarray, y: np.ndarray, target: np.ndarray):
    """pi(K Y) - target (n,2) and where Y.z > 1e-3."""
    front = y[:, 2] > Z_MIN
    q = y @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.stack([q[:, 0] / q[:, 2] - target[:, 0], q[:, 1] / q[:, 2] - target[:, 1]], 1)
    return r, front, q


def point_errors(R: np.ndarray, T: np.ndarray, K: np.ndarray, c: Correspondences, symmetric: bool = True
                 ) -> np.ndarray:
    """`point_error` per correspondence: max of the forward and backward reprojection errors
    (pixels; inf behind a camera)."""
    y = c.x_t @ R.T + T
    rf, okf, _ = _project(K, y, c.p_hat)
    e = np.where(okf, np.sqrt(rf[:, 0] * rf[:, 0] + rf[:, 1] * rf[:, 1]), np.inf)
    if not symmetric:
        return e
    wv = (c.x_t1 - T) @ R
    rb, okb, _ = _project(K, wv, c.p)
    eb = np.where(okb, np.sqrt(rb[:, 0] * rb[:, 0] + rb[:, 1] * rb[:, 1]), np.inf)
    return np.where(okf & okb, np.maximum(e, eb), np.inf)


def _skew(v: np.ndarray) -> np.ndarray:
    """(n,3) -> (n,3,3) cross-product matrices."""
    z = np.zeros(v.shape[0])
    return np.stack([z, -v[:, 2], v[:, 1], v[:, 2], z, -v[:, 0], -v[:, 1], v[:, 0], z], 1).reshape(-1, 3, 3)


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector w (Rodrigues; nalgebra's `new(axisangle)`)."""
    th = float(np.linalg.norm(w))
    if th == 0.0:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1.0 - math.cos(th)) * (kx @ kx)


def refine_motion(R: np.ndarray, T: np.ndarray, K: np.ndarray, c: Correspondences, symmetric: bool,
                  iterations: int, huber_px: float) -> Tuple[np.ndarray, np.ndarray]:
    """`stereo_pnp::refine_motion`: Gauss-Newton on the reprojection residuals, left
    perturbation [R|T] <- exp(xi) [R|T] (nalgebra's Isometry3::new(dt, dw) * m), Huber
    weights min(1, huber/|r|), stop when |xi| < 1e-12 or the system is not positive definite."""
    n = len(c)
    for _ in range(iterations):
        H = np.zeros((6, 6))
        gv = np.zeros(6)
        y = c.x_t @ R.T + T
        blocks = []
        r, ok, q = _project(K, y, c.p_hat)
        A = np.zeros((n, 3, 6))
        A[:, :, :3] = np.eye(3)
        A[:, :, 3:] = -_skew(y)
        blocks.append((r, ok, q, A))
        if symmetric:
            wv = (c.x_t1 - T) @ R
            rb, okb, qb = _project(K, wv, c.p)
            B = np.zeros((n, 3, 6))
            B[:, :, :3] = -R.T
            B[:, :, 3:] = R.T @ _skew(c.x_t1)
            blocks.append((rb, okb, qb, B))
        for r, ok, q, A in blocks:
            r, q, A = r[ok], q[ok], A[ok]
            iz = 1.0 / q[:, 2]
            zr = np.zeros_like(iz)
            D = np.stack([iz, zr, -q[:, 0] * iz * iz, zr, iz, -q[:, 1] * iz * iz], 1).reshape(-1, 2, 3) @ K
            J = D @ A                                                      # (m,2,6)
            nr = np.sqrt(r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1])
            rho = np.where(nr > huber_px, huber_px / np.where(nr > 0, nr, 1.0), 1.0)
            H += np.einsum("m,mka,mkb->ab", rho, J, J)
            gv += np.einsum("m,mka,mk->a", rho, J, r)
        try:
            L = np.linalg.cholesky(H)
        except np.linalg.LinAlgError:
            break
        xi = np.linalg.solve(L.T, np.linalg.solve(L, -gv))
        if not np.isfinite(xi).all():
            break
        Rs = exp_so3(xi[3:])
        R, T = Rs @ R, Rs @ T + xi[:3]
        if np.linalg.norm(xi) < 1e-12:
            break
    return R, T


def _spread(a, b, c) -> bool:
    u, v, w = b - a, c - a, c - b
    area2 = float(np.linalg.norm(np.cross(u, v)))
    longest = max(float(np.linalg.norm(u)), float(np.linalg.norm(v)), float(np.linalg.norm(w)))
    return longest > 1e-9 and area2 > 1e-3 * longest * longest


def _seqsum(a: np.ndarray) -> float:
    """The crate's left-to-right sum."""
    return float(np.cumsum(a)[-1]) if a.size else 0.0


@dataclass
class RigidMotionFit:
    R: np.ndarray
    T: np.ndarray
    inliers: int
    correspondences: int
    iterations: int
    rmse_px: float
    inlier_threshold_px: float
    inlier_mask: np.ndarray


def ransac_rigid_motion(c: Correspondences, K: np.ndarray, cfg: PoseRansacConfig = PoseRansacConfig()
                        ) -> RigidMotionFit:
    """`stereo_pnp::ransac_rigid_motion` (steps 3-4 of the module doc)."""
    _check_k(K)
    K = np.asarray(K, dtype=np.float64)
    n = len(c)
    need_min = max(cfg.min_inliers, 3)
    if n < need_min:
        raise PnpError(f"stereo PnP correspondences: {n} correspondences, need at least {need_min}")
    tau = cfg.inlier_px
    errors = lambda R, T: point_errors(R, T, K, c, cfg.symmetric)  # noqa: E731
    rng = ChaCha8Rng(cfg.seed)
    best = None
    needed = cfg.max_iterations
    drawn = attempts = 0
    lo_it = min(cfg.min_iterations, cfg.max_iterations)
    while drawn < min(max(needed, lo_it), cfg.max_iterations) and attempts < 20 * cfg.max_iterations:
        attempts += 1
        i, j, l = rng.gen_range(n), rng.gen_range(n), rng.gen_range(n)
        if i == j or j == l or i == l:
            continue
        if not _spread(c.x_t[i], c.x_t[j], c.x_t[l]) or not _spread(c.x_t1[i], c.x_t1[j], c.x_t1[l]):
            continue
        drawn += 1
        idx = [i, j, l]
        try:
            R, T = rigid_transform_3d(c.x_t[idx], c.x_t1[idx])
        except (PnpError, np.linalg.LinAlgError):
            continue
        e = errors(R, T)
        cost = _seqsum(np.minimum(e * e, tau * tau))
        if best is None or cost < best[0]:
            best = (cost, R, T)
            w = float(np.count_nonzero(e <= tau)) / n
            p_good = w * w * w
            if p_good >= 1.0 - 1e-12:
                needed = 0
            elif p_good <= 0.0:
                needed = cfg.max_iterations
            else:
                it = math.log(1.0 - cfg.confidence) / math.log(1.0 - p_good)
                needed = int(min(math.ceil(it), float(cfg.max_iterations)))
    if best is None:
        raise PnpError(f"stereo PnP correspondences: no non-degenerate sample of 3 among {n} correspondences")
    _, R, T = best
    mask = errors(R, T) <= tau
    inl = c.subset(mask)
    if len(inl) >= 3:
        try:
            R2, T2 = rigid_transform_3d(inl.x_t, inl.x_t1)
            refit = errors(R2, T2) <= tau
            if np.count_nonzero(refit) >= len(inl):
                R, T, mask = R2, T2, refit
        except (PnpError, np.linalg.LinAlgError):
            pass
    tau_r = tau
    for _ in range(cfg.refine_rounds):
        inl = c.subset(mask)
        if len(inl) < 3:
            break
        Rr, Tr = refine_motion(R, T, K, inl, cfg.symmetric, cfg.gauss_newton_iterations, tau_r)
        e = errors(Rr, Tr)
        next_tau = tau_r
        if cfg.adaptive_threshold:
            ie = np.sort(e[mask])
            median = float(ie[len(ie) // 2])
            next_tau = min(tau, max(cfg.min_inlier_px, cfg.adaptive_factor * median))
        new_mask = e <= next_tau
        if np.count_nonzero(new_mask) < need_min:
            R, T = Rr, Tr
            mask = e <= tau_r
            break
        R, T = Rr, Tr
        tau_r = next_tau
        same = bool(np.array_equal(new_mask, mask))
        mask = new_mask
        if same:
            break
    e = errors(R, T)
    inliers = int(np.count_nonzero(mask))
    if inliers < need_min:
        raise PnpError(f"stereo PnP fit: {inliers} inliers of {n} correspondences (tau = {tau_r} px), need {need_min}")
    rmse = math.sqrt(_seqsum(e[mask] * e[mask]) / inliers)
    return RigidMotionFit(R, T, inliers, n, drawn, rmse, tau_r, mask)


@dataclass
class StereoPnpEstimate:
    R: np.ndarray
    T: np.ndarray
    matches: int
    fit: RigidMotionFit


def estimate_stereo_motion(gray_t: np.ndarray, gray_t1: np.ndarray, depth_t: np.ndarray, depth_t1: np.ndarray,
                           K: np.ndarray, cfg: StereoPnpConfig = StereoPnpConfig()) -> StereoPnpEstimate:
    """`stereo_pnp::estimate_stereo_motion` with `MatchSource::Lk` (no initial flow, no mask):
    gray images (H,W) f32 in [0,1], depths (H,W) metres (<= 0 / non-finite: none), K (3,3)."""
    prev = LkPyramid(gray_t, cfg.lk.levels)
    nxt = LkPyramid(gray_t1, cfg.lk.levels)
    pts = select_points(prev, cfg.features)
    p, q = track_points(prev, nxt, pts, None, cfg.lk)
    corr = back_project_matches(np.asarray(depth_t, np.float32), np.asarray(depth_t1, np.float32), K, p, q,
                                cfg.min_depth_m, cfg.max_depth_m)
    fit = ransac_rigid_motion(corr, K, cfg.ransac)
    return StereoPnpEstimate(fit.R, fit.T, int(p.shape[0]), fit)


def motion_to_pose_vec(R: np.ndarray, T: np.ndarray) -> np.ndarray:
    """`geometry::isometry_to_pose_vec`: [tx, ty, tz, rx, ry, rz] with R = Rx Ry Rz."""
    sy = min(max(float(R[0, 2]), -1.0), 1.0)
    ry = math.asin(sy)
    if abs(sy) < 1.0 - 1e-12:
        rx, rz = math.atan2(-R[1, 2], R[2, 2]), math.atan2(-R[0, 1], R[0, 0])
    else:
        rx, rz = math.atan2(R[1, 0], R[1, 1]), 0.0
    return np.array([T[0], T[1], T[2], rx, ry, rz])


def stereo_pnp_poses(left_t, left_t1, depth_t, depth_t1, K, seed: int,
                     sample_index: Optional[Sequence[int]] = None) -> List[Optional[np.ndarray]]:
    """`train::pnp_start::stereo_pnp_poses`: the stereo-PnP motion [tx, ty, tz, rx, ry, rz]
    (f32 values, T_t->t+1) per sample of a batch, None where the fit failed. Images (N,3,H,W)
    (torch or numpy; their luma is taken in f32 as the crate's), depths (N,1,H,W) metres, K
    (N,3,3). Sample i's RANSAC is seeded with `seed + i`, i = `sample_index[i]` when given (a
    rank's share of a global batch: its samples' positions in that batch)."""
    def arr(x):
        if hasattr(x, "detach"):
            x = x.detach().cpu().numpy()
        return np.asarray(x)
    lt, lt1, dt, dt1, kk = (arr(x) for x in (left_t, left_t1, depth_t, depth_t1, K))
    n = lt.shape[0]
    idx = list(range(n)) if sample_index is None else list(sample_index)
    out: List[Optional[np.ndarray]] = []
    for i in range(n):
        cfg = StereoPnpConfig(ransac=PoseRansacConfig(seed=(seed + idx[i]) & MASK64))
        k32 = kk[i].astype(np.float32).astype(np.float64)  # the crate's K is an f32 tensor
        try:
            e = estimate_stereo_motion(gray_from_planes(*lt[i].astype(np.float32)),
                                       gray_from_planes(*lt1[i].astype(np.float32)),
                                       dt[i, 0].astype(np.float32), dt1[i, 0].astype(np.float32), k32, cfg)
        except PnpError:
            out.append(None)
            continue
        out.append(motion_to_pose_vec(e.R, e.T).astype(np.float32))
    return out


__all__ = ["ChaCha8Rng", "chacha_block", "LkConfig", "FeatureConfig", "PoseRansacConfig", "StereoPnpConfig",
           "PnpError", "LkPyramid", "gray_from_planes", "select_points", "track_points", "back_project_matches",
           "rigid_transform_3d", "refine_motion", "ransac_rigid_motion", "estimate_stereo_motion",
           "motion_to_pose_vec", "stereo_pnp_poses", "point_errors"]
