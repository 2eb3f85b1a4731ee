//! Exact per-pixel ray casting of a [`Scene`] snapshot (one ray through each pixel centre,
//! analytic ray/plane and ray/oriented-box intersection, nearest hit wins), and the
//! ground-truth correspondences between two views (flow, disparity) with a real visibility
//! test: the point seen at pixel `p` in view A is moved with its owner to the time of view B,
//! projected to `p'`, and a ray is cast from B through `p'`; the point is visible
//! (non-occluded) when nothing is hit in front of it.

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};
use rayon::prelude::*;

use super::scene::{CAMERA_HEIGHT, Scene};
use super::texture;
use crate::data::image::ImageF32;
use crate::data::kitti::Calib;

/// Nearest accepted hit distance along a ray (camera depth units), metres.
const NEAR: f64 = 0.05;
/// Relative depth tolerance of the visibility test.
const VIS_TOL: f64 = 1e-6;
/// Baked lighting per box face, indexed `2·axis + (normal sign > 0)`:
/// −x, +x, −y (top, y is down), +y (bottom), −z, +z.
const FACE_LIGHT: [f64; 6] = [0.80, 0.88, 1.0, 0.45, 0.93, 0.72];

/// Which camera of the rig.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Eye {
    /// The left colour camera (KITTI cam 2), the reference.
    Left,
    /// The right colour camera (KITTI cam 3), `baseline` metres to the right.
    Right,
}

/// Pinhole camera of both eyes: intrinsics, baseline and image size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rig {
    /// Intrinsics and baseline.
    pub calib: Calib,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
}

struct PlacedBox {
    index: usize,
    /// Box frame → world rotation R (columns = box axes in world).
    rot: Matrix3<f64>,
    centre: Vector3<f64>,
    half: Vector3<f64>,
    radius: f64,
}

/// The scene frozen at one time: every box placed in the world.
pub struct Snapshot<'a> {
    scene: &'a Scene,
    /// Time in frames.
    pub time: f64,
    /// Left camera → world.
    pub cam_to_world: Isometry3<f64>,
    owners: Vec<Isometry3<f64>>,
    boxes: Vec<PlacedBox>,
}

impl<'a> Snapshot<'a> {
    /// Places every box of `scene` at time `t`.
    pub fn new(scene: &'a Scene, t: f64) -> Self {
        let owners: Vec<Isometry3<f64>> = (0..=scene.objects.len())
            .map(|o| scene.owner_pose(o as u16, t))
            .collect();
        let boxes = scene
            .boxes
            .iter()
            .enumerate()
            .map(|(index, b)| {
                let w = owners[b.owner as usize] * b.box_to_owner;
                PlacedBox {
                    index,
                    rot: *w.rotation.to_rotation_matrix().matrix(),
                    centre: w.translation.vector,
                    half: b.half,
                    radius: b.half.norm(),
                }
            })
            .collect();
        Snapshot {
            scene,
            time: t,
            cam_to_world: scene.camera.pose(t),
            owners,
            boxes,
        }
    }

    /// Eye → world transform.
    pub fn eye_to_world(&self, eye: Eye, rig: &Rig) -> Isometry3<f64> {
        match eye {
            Eye::Left => self.cam_to_world,
            Eye::Right => self.cam_to_world * Isometry3::translation(rig.calib.baseline, 0.0, 0.0),
        }
    }

    /// Owner → world transform (owner 0 = static).
    pub fn owner_to_world(&self, owner: u16) -> &Isometry3<f64> {
        &self.owners[owner as usize]
    }
}

/// What a ray hit.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Hit {
    /// Ray parameter = depth along the eye's z axis (rays have unit z in eye coordinates).
    pub t: f64,
    /// `None` for the road plane, `Some(i)` for box `i`.
    pub boxi: Option<usize>,
    /// Face index (boxes).
    pub face: usize,
    /// Hit point in box coordinates (boxes) or world coordinates (road).
    pub local: Vector3<f64>,
    /// Unit surface normal, world.
    pub normal: Vector3<f64>,
}

/// The boxes that can be hit by a ray through (or just outside) the image of one eye, each
/// with a conservative bound of its projection in normalised image coordinates.
pub(crate) struct Culled<'s, 'a> {
    snap: &'s Snapshot<'a>,
    pub eye_to_world: Isometry3<f64>,
    /// `(box index, [xmin, xmax, ymin, ymax])` of `x/z`, `y/z`, in scene order.
    candidates: Vec<(usize, [f64; 4])>,
}

impl<'s, 'a> Culled<'s, 'a> {
    /// Frustum-culls the snapshot's boxes for `eye` (one pixel of margin around the image)
    /// and bounds each survivor's projection by that of its 8 corners (the whole plane when a
    /// corner is near or behind the eye). Culling never changes a cast's result.
    pub fn new(snap: &'s Snapshot<'a>, eye: Eye, rig: &Rig) -> Self {
        let eye_to_world = snap.eye_to_world(eye, rig);
        let c = &rig.calib;
        let (w, h) = (rig.width as f64, rig.height as f64);
        // Inward normals of the four side planes (through the eye centre).
        let planes = [
            Vector3::new(1.0, 0.0, (2.0 + c.cx) / c.fx),
            Vector3::new(-1.0, 0.0, (w + 1.0 - c.cx) / c.fx),
            Vector3::new(0.0, 1.0, (2.0 + c.cy) / c.fy),
            Vector3::new(0.0, -1.0, (h + 1.0 - c.cy) / c.fy),
        ]
        .map(|n| n.normalize());
        let world_to_eye = eye_to_world.inverse();
        let candidates = snap
            .boxes
            .iter()
            .enumerate()
            .filter_map(|(i, b)| {
                let p = world_to_eye.transform_point(&Point3::from(b.centre)).coords;
                let visible = p.z + b.radius > NEAR && planes.iter().all(|n| n.dot(&p) > -b.radius);
                visible.then(|| (i, Self::bound(&world_to_eye, b)))
            })
            .collect();
        Culled {
            snap,
            eye_to_world,
            candidates,
        }
    }

    fn bound(world_to_eye: &Isometry3<f64>, b: &PlacedBox) -> [f64; 4] {
        let mut r = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        for k in 0..8 {
            let sgn = |bit: usize| if k & bit == 0 { -1.0 } else { 1.0 };
            let corner = b.centre
                + b.rot * Vector3::new(sgn(1) * b.half.x, sgn(2) * b.half.y, sgn(4) * b.half.z);
            let q = world_to_eye.transform_point(&Point3::from(corner));
            if q.z <= 0.5 * NEAR {
                return [
                    f64::NEG_INFINITY,
                    f64::INFINITY,
                    f64::NEG_INFINITY,
                    f64::INFINITY,
                ];
            }
            let (x, y) = (q.x / q.z, q.y / q.z);
            r = [r[0].min(x), r[1].max(x), r[2].min(y), r[3].max(y)];
        }
        let m = 1e-9;
        [r[0] - m, r[1] + m, r[2] - m, r[3] + m]
    }

    /// World direction (unit eye-z) of the eye ray through `(xn, yn, 1)`.
    pub fn dir(&self, xn: f64, yn: f64) -> Vector3<f64> {
        self.eye_to_world.rotation * Vector3::new(xn, yn, 1.0)
    }

    /// Nearest hit with `t > NEAR` of the eye ray through `(xn, yn, 1)`; `t` is the depth along
    /// the eye's z axis.
    pub fn cast(&self, xn: f64, yn: f64) -> Option<Hit> {
        let o = self.eye_to_world.translation.vector;
        let d = self.dir(xn, yn);
        let mut best: Option<Hit> = None;
        if d.y > 1e-12 {
            let t = (CAMERA_HEIGHT - o.y) / d.y;
            if t > NEAR {
                best = Some(Hit {
                    t,
                    boxi: None,
                    face: 2,
                    local: o + d * t,
                    normal: Vector3::new(0.0, -1.0, 0.0),
                });
            }
        }
        for (i, r) in &self.candidates {
            if xn < r[0] || xn > r[1] || yn < r[2] || yn > r[3] {
                continue;
            }
            let b = &self.snap.boxes[*i];
            let lo = b.rot.tr_mul(&(o - b.centre));
            let ld = b.rot.tr_mul(&d);
            let (mut tmin, mut tmax, mut axis) = (f64::NEG_INFINITY, f64::INFINITY, 0usize);
            let mut miss = false;
            for a in 0..3 {
                if ld[a].abs() < 1e-15 {
                    if lo[a].abs() > b.half[a] {
                        miss = true;
                        break;
                    }
                    continue;
                }
                let inv = 1.0 / ld[a];
                let (mut t1, mut t2) = ((-b.half[a] - lo[a]) * inv, (b.half[a] - lo[a]) * inv);
                if t1 > t2 {
                    std::mem::swap(&mut t1, &mut t2);
                }
                if t1 > tmin {
                    tmin = t1;
                    axis = a;
                }
                tmax = tmax.min(t2);
            }
            if miss || tmin > tmax || tmin <= NEAR {
                continue;
            }
            if best.as_ref().is_some_and(|h| h.t <= tmin) {
                continue;
            }
            let sign = if ld[axis] > 0.0 { -1.0 } else { 1.0 };
            let mut local = lo + ld * tmin;
            local[axis] = sign * b.half[axis];
            let mut n_local = Vector3::zeros();
            n_local[axis] = sign;
            best = Some(Hit {
                t: tmin,
                boxi: Some(b.index),
                face: 2 * axis + usize::from(sign > 0.0),
                local,
                normal: b.rot * n_local,
            });
        }
        best
    }
}

/// One rendered view with per-pixel geometry.
pub struct ViewRender {
    /// Which eye.
    pub eye: Eye,
    /// Time (frames).
    pub time: f64,
    /// The colour image.
    pub image: ImageF32,
    /// Depth along the eye's z axis, metres (`INFINITY` = sky), row-major.
    pub depth: Vec<f64>,
    /// Owner of the surface seen (0 = static or sky, k = moving object k).
    pub owner: Vec<u16>,
    /// Whether the pixel sees the sky.
    pub sky: Vec<bool>,
    /// The point seen, in its owner's frame (world for static), or the world direction (sky).
    pub point: Vec<Vector3<f64>>,
}

fn shade_hit(scene: &Scene, hit: &Hit, d: &Vector3<f64>, fx: f64, antialias: bool) -> [f64; 3] {
    let dist = hit.t * d.norm();
    let cos = (hit.normal.dot(d) / d.norm()).abs().max(0.25);
    let fp = if antialias { dist / (fx * cos) } else { 0.0 };
    match hit.boxi {
        None => scene.road.shade(hit.local.x, hit.local.z, 1.0, fp),
        Some(i) => {
            let b = &scene.boxes[i];
            let (q, h) = (&hit.local, &b.half);
            let axis = hit.face / 2;
            let (s, t) = match axis {
                0 => (q.z + h.z, h.y - q.y),
                1 => (q.x + h.x, q.z + h.z),
                _ => (q.x + h.x, h.y - q.y),
            };
            b.material
                .shade_face(hit.face, s, t, FACE_LIGHT[hit.face], fp)
        }
    }
}

/// How images are rendered (ground truth is always that of the pixel-centre ray).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RenderOptions {
    /// Fade texture detail of 2–4 pixels and finer with the pixel footprint ([`texture::lod`]).
    pub antialias_textures: bool,
    /// Colour = box-filtered mean of an `n × n` grid of rays inside the pixel (1 = the centre
    /// ray only). Anti-aliases silhouettes; depth, flow and masks stay those of the centre.
    pub supersample: usize,
}

fn colour_of(scene: &Scene, hit: Option<&Hit>, d: &Vector3<f64>, fx: f64, aa: bool) -> [f64; 3] {
    match hit {
        Some(h) => shade_hit(scene, h, d, fx, aa),
        None => {
            let dn = d.normalize();
            texture::sky([dn.x, dn.y, dn.z], scene.sky_seed)
        }
    }
}

/// Renders `eye` at the snapshot's time: the geometry of one ray per pixel centre and the
/// colour of `opts.supersample²` rays per pixel, rows in parallel.
pub fn render_view(snap: &Snapshot, eye: Eye, rig: &Rig, opts: RenderOptions) -> ViewRender {
    let culled = Culled::new(snap, eye, rig);
    let (w, h) = (rig.width, rig.height);
    let c = rig.calib;
    let scene = snap.scene;
    let n_ss = opts.supersample.max(1);
    let aa = opts.antialias_textures;
    type Px = ([f64; 3], f64, u16, bool, Vector3<f64>);
    let rows: Vec<Vec<Px>> = (0..h)
        .into_par_iter()
        .map(|y| {
            (0..w)
                .map(|x| {
                    let norm = |px: f64, py: f64| ((px - c.cx) / c.fx, (py - c.cy) / c.fy);
                    let (xn, yn) = norm(x as f64, y as f64);
                    let d = culled.dir(xn, yn);
                    let hit = culled.cast(xn, yn);
                    let rgb = if n_ss == 1 {
                        colour_of(scene, hit.as_ref(), &d, c.fx, aa)
                    } else {
                        let mut acc = [0.0; 3];
                        for j in 0..n_ss {
                            for i in 0..n_ss {
                                let ox = (i as f64 + 0.5) / n_ss as f64 - 0.5;
                                let oy = (j as f64 + 0.5) / n_ss as f64 - 0.5;
                                // An odd grid's middle ray is the centre ray: reuse it.
                                let col = if ox == 0.0 && oy == 0.0 {
                                    colour_of(scene, hit.as_ref(), &d, c.fx, aa)
                                } else {
                                    let (sx, sy) = norm(x as f64 + ox, y as f64 + oy);
                                    let sd = culled.dir(sx, sy);
                                    let sh = culled.cast(sx, sy);
                                    colour_of(scene, sh.as_ref(), &sd, c.fx, aa)
                                };
                                for k in 0..3 {
                                    acc[k] += col[k];
                                }
                            }
                        }
                        let m = (n_ss * n_ss) as f64;
                        [acc[0] / m, acc[1] / m, acc[2] / m]
                    };
                    match hit {
                        Some(hit) => {
                            let (owner, point) = match hit.boxi {
                                None => (0, hit.local),
                                Some(i) => {
                                    let b = &snap.boxes[i];
                                    let world = b.rot * hit.local + b.centre;
                                    let owner = scene.boxes[i].owner;
                                    let p = snap.owners[owner as usize]
                                        .inverse_transform_point(&Point3::from(world))
                                        .coords;
                                    (owner, p)
                                }
                            };
                            (rgb, hit.t, owner, false, point)
                        }
                        None => (rgb, f64::INFINITY, 0, true, d.normalize()),
                    }
                })
                .collect()
        })
        .collect();
    let mut image = ImageF32::new(w, h);
    let n = w * h;
    let mut depth = vec![0.0; n];
    let mut owner = vec![0; n];
    let mut sky = vec![false; n];
    let mut point = vec![Vector3::zeros(); n];
    for (y, row) in rows.into_iter().enumerate() {
        for (x, (rgb, z, o, s, p)) in row.into_iter().enumerate() {
            let i = y * w + x;
            image.set_pixel(x, y, [rgb[0] as f32, rgb[1] as f32, rgb[2] as f32]);
            depth[i] = z;
            owner[i] = o;
            sky[i] = s;
            point[i] = p;
        }
    }
    ViewRender {
        eye,
        time: snap.time,
        image,
        depth,
        owner,
        sky,
        point,
    }
}

/// Whether the body centre of moving object `id` is the first thing the left camera sees along
/// its ray at time 0 (used to place cars where they are visible).
pub(crate) fn centre_visible(scene: &Scene, rig: &Rig, id: u16) -> bool {
    let snap = Snapshot::new(scene, 0.0);
    let culled = Culled::new(&snap, Eye::Left, rig);
    let o = &scene.objects[id as usize - 1];
    let pw = o.trajectory.pose(0.0) * Point3::from(o.centre);
    let pc = snap.cam_to_world.inverse_transform_point(&pw);
    if pc.z <= NEAR {
        return false;
    }
    culled
        .cast(pc.x / pc.z, pc.y / pc.z)
        .and_then(|h| h.boxi)
        .is_some_and(|b| scene.boxes[b].owner == id)
}

/// Where each pixel of a view goes in another view.
pub struct Correspondence {
    /// Target x minus source x, pixels.
    pub u: Vec<f64>,
    /// Target y minus source y, pixels.
    pub v: Vec<f64>,
    /// Depth of the point in the target eye, metres (`INFINITY` for sky).
    pub depth_b: Vec<f64>,
    /// The point is in front of the target camera (its correspondence is defined).
    pub occ: Vec<bool>,
    /// Additionally inside `[0, W−1]×[0, H−1]` of the target and not occluded there.
    pub noc: Vec<bool>,
}

/// Moves every pixel's point of `view` (rendered at its own time) with its owner to `snap_b`'s
/// time, projects it into `eye_b`, and tests its visibility by re-casting.
pub fn correspond(view: &ViewRender, snap_b: &Snapshot, eye_b: Eye, rig: &Rig) -> Correspondence {
    let culled = Culled::new(snap_b, eye_b, rig);
    let world_to_b = culled.eye_to_world.inverse();
    let (w, h) = (rig.width, rig.height);
    let c = rig.calib;
    let (xmax, ymax) = ((w - 1) as f64, (h - 1) as f64);
    type Px = (f64, f64, f64, bool, bool);
    let rows: Vec<Vec<Px>> = (0..h)
        .into_par_iter()
        .map(|y| {
            (0..w)
                .map(|x| {
                    let i = y * w + x;
                    let (px, py) = (x as f64, y as f64);
                    let (xb, finite) = if view.sky[i] {
                        (world_to_b.rotation * view.point[i], false)
                    } else {
                        let world = snap_b.owners[view.owner[i] as usize]
                            .transform_point(&Point3::from(view.point[i]));
                        (world_to_b.transform_point(&world).coords, true)
                    };
                    let min_z = if finite { NEAR } else { 1e-9 };
                    if xb.z <= min_z {
                        return (0.0, 0.0, f64::INFINITY, false, false);
                    }
                    let (xn, yn) = (xb.x / xb.z, xb.y / xb.z);
                    let (ub, vb) = (c.fx * xn + c.cx, c.fy * yn + c.cy);
                    let depth_b = if finite { xb.z } else { f64::INFINITY };
                    let inside = (0.0..=xmax).contains(&ub) && (0.0..=ymax).contains(&vb);
                    let visible = inside && {
                        match culled.cast(xn, yn) {
                            None => !finite,
                            Some(hit) => finite && hit.t >= xb.z * (1.0 - VIS_TOL),
                        }
                    };
                    (ub - px, vb - py, depth_b, true, visible)
                })
                .collect()
        })
        .collect();
    let n = w * h;
    let mut out = Correspondence {
        u: Vec::with_capacity(n),
        v: Vec::with_capacity(n),
        depth_b: Vec::with_capacity(n),
        occ: Vec::with_capacity(n),
        noc: Vec::with_capacity(n),
    };
    for (u, v, d, occ, noc) in rows.into_iter().flatten() {
        out.u.push(u);
        out.v.push(v);
        out.depth_b.push(d);
        out.occ.push(occ);
        out.noc.push(noc);
    }
    out
}
