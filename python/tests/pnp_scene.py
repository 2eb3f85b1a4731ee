"""A synthetic stereo-odometry pair with exact depth and known camera motion, rendered
without the crate: a ground plane, a back wall and a side wall, each with a smooth random
texture fixed to the world, seen by a pinhole camera at t and after the motion
X_t+1 = R X_t + T (R = Rx Ry Rz of the pose vector's angles, the crate's convention).
Rendering is exact ray casting (one sample per pixel centre), the depth the hit's z."""
import numpy as np

W, H = 128, 64
K = np.array([[100.0, 0.0, 63.5], [0.0, 100.0, 31.5], [0.0, 0.0, 1.0]])
# (normal n, offset d: n . X = d), and the two world axes its texture is laid along
PLANES = (
    (np.array([0.0, 1.0, 0.0]), 1.2, (0, 2)),    # ground, 1.2 m below the camera (y down)
    (np.array([0.0, 0.0, 1.0]), 9.0, (0, 1)),    # back wall at 9 m
    (np.array([1.0, 0.0, 0.0]), -3.0, (2, 1)),   # side wall 3 m to the left
)


def euler(rx, ry, rz):
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rx @ Ry @ Rz


class Texture:
    """Smooth value noise fixed to each plane: a random lattice (0.25 m and 0.125 m cells),
    interpolated with smoothstep weights (C1, not periodic within the scene)."""

    def __init__(self, seed, cell=0.25, size=256):
        rng = np.random.default_rng(seed)
        self.grids = [(rng.random((size, size)), rng.random((size, size))) for _ in PLANES]
        self.cell, self.size = cell, size

    def _noise(self, g, a, b):
        u, v = a + self.size / 2, b + self.size / 2
        i, j = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        s = lambda t: t * t * (3.0 - 2.0 * t)  # noqa: E731
        fu, fv = s(u - i), s(v - j)
        at = lambda di, dj: g[(i + di) % self.size, (j + dj) % self.size]  # noqa: E731
        return (at(0, 0) * (1 - fu) + at(1, 0) * fu) * (1 - fv) + (at(0, 1) * (1 - fu) + at(1, 1) * fu) * fv

    def __call__(self, k, a, b):
        g1, g2 = self.grids[k]
        return 0.65 * self._noise(g1, a / self.cell, b / self.cell) + 0.35 * self._noise(g2, 2 * a / self.cell,
                                                                                         2 * b / self.cell)


def render(tex, R=np.eye(3), T=np.zeros(3)):
    """Image (3,H,W) f32 and depth (H,W) f32 of the camera whose points are X_cam = R X_t + T."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ray = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T   # z = 1
    o = -R.T @ T
    dirs = ray @ R                      # R^T ray, in the frame at t
    best = np.full(ray.shape[0], np.inf)
    val = np.zeros(ray.shape[0])
    for k, (n, d, (ia, ib)) in enumerate(PLANES):
        den = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (d - n @ o) / den
        hit = (t > 0.1) & (t < best)
        x = o[None, :] + t[:, None] * dirs
        shade = tex(k, x[:, ia], x[:, ib])
        val = np.where(hit, shade, val)
        best = np.where(hit, t, best)
    img = np.clip(0.15 + 0.7 * val, 0, 1).reshape(H, W)
    rgb = np.stack([img, 0.9 * img + 0.05, 0.8 * img + 0.1]).astype(np.float32)
    return rgb, best.reshape(H, W).astype(np.float32)


def pair(seed=0, pose=(0.12, -0.03, 0.5, 0.01, -0.02, 0.005)):
    """(img_t, img_t1, depth_t, depth_t1, K, pose) for the motion `pose` = [t; rx ry rz]."""
    tex = Texture(seed)
    pose = np.asarray(pose, dtype=np.float64)
    R = euler(*pose[3:])
    i0, d0 = render(tex)
    i1, d1 = render(tex, R, pose[:3])
    return i0, i1, d0, d1, K.copy(), pose
