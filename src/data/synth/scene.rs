//! The procedural street scene: static geometry (road plane, kerbs, facades, parked cars,
//! poles), independently moving cars with analytic trajectories, and the stereo rig's path.
//!
//! World frame = KITTI camera frame of the left camera at time 0 (x right, y down, z forward);
//! the road is the plane `y = CAMERA_HEIGHT`. Time is measured in frames (continuous).
//!
//! The rig drives along +z either at one constant speed ([`SpeedProfile::Constant`]) or with a
//! [`VariedDrive`] ([`SpeedProfile::Varied`]): speeds changing from frame to frame, stops, and
//! a gently wandering heading. Either way its pose is a closed-form function of time
//! ([`CameraPath::pose`]) that rendering and every piece of ground truth evaluate alike.

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::raycast::centre_visible;
use super::texture::{Material, Pattern, Rgb};
use super::{SpeedProfile, SynthConfig};
use crate::data::kitti::pose::euler_to_matrix;

/// Height of the cameras above the road, metres (KITTI: 1.65).
pub const CAMERA_HEIGHT: f64 = 1.65;
/// Lane width, metres.
pub const LANE_WIDTH: f64 = 3.5;
/// Width of the parking strips on both sides of the two lanes, metres.
pub const PARKING_WIDTH: f64 = 2.3;

/// The kinds of independently moving cars.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MotionKind {
    /// Driving ahead of the camera in its lane.
    Ahead,
    /// Coming towards the camera in the other lane.
    Oncoming,
    /// Crossing the street at a side street.
    Crossing,
    /// Turning on a circular arc (rotating about the vertical axis).
    Turning,
}

/// An object-to-world trajectory as a function of time in frames.
#[derive(Clone, Debug, PartialEq)]
pub enum Trajectory {
    /// Constant velocity: ground point `start + velocity·t`, heading `yaw` (rotation about y).
    Linear {
        /// Ground position at t = 0 (world).
        start: Vector3<f64>,
        /// Metres per frame (world).
        velocity: Vector3<f64>,
        /// Heading, radians: the car's +z axis is `(sin yaw, 0, cos yaw)`.
        yaw: f64,
    },
    /// Constant-speed circular arc in the ground plane, heading tangent to the arc.
    Arc {
        /// Centre of the circle (on the ground).
        centre: Vector3<f64>,
        /// Radius, metres.
        radius: f64,
        /// Angle at t = 0: position `centre + r·(cos a, 0, sin a)`.
        angle0: f64,
        /// Angular rate, radians per frame (sign = turning direction).
        omega: f64,
    },
}

impl Trajectory {
    /// Object-to-world transform at time `t` (frames).
    pub fn pose(&self, t: f64) -> Isometry3<f64> {
        match *self {
            Trajectory::Linear {
                start,
                velocity,
                yaw,
            } => iso(start + velocity * t, yaw),
            Trajectory::Arc {
                centre,
                radius,
                angle0,
                omega,
            } => {
                let a = angle0 + omega * t;
                let p = centre + Vector3::new(radius * a.cos(), 0.0, radius * a.sin());
                let yaw = if omega >= 0.0 {
                    -a
                } else {
                    std::f64::consts::PI - a
                };
                iso(p, yaw)
            }
        }
    }
}

fn iso(p: Vector3<f64>, yaw: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(p),
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), yaw),
    )
}

/// An oriented box `{|q_i| ≤ half_i}` in its own frame, placed in its owner's frame.
#[derive(Clone, Debug, PartialEq)]
pub struct BoxShape {
    /// 0 = static scene, `k` = moving object with id `k`.
    pub owner: u16,
    /// Box frame → owner frame.
    pub box_to_owner: Isometry3<f64>,
    /// Half extents, metres.
    pub half: Vector3<f64>,
    /// Surface material.
    pub material: Material,
}

/// A moving car.
#[derive(Clone, Debug, PartialEq)]
pub struct MovingObject {
    /// Instance id (`obj_map` value), ≥ 1.
    pub id: u16,
    /// How it moves.
    pub kind: MotionKind,
    /// Its object-to-world trajectory.
    pub trajectory: Trajectory,
    /// The point (object frame) whose motion is reported as the object's motion: the centre
    /// of the car body.
    pub centre: Vector3<f64>,
}

/// The stereo rig's path: forward motion with a lateral sway and small rotations.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraPath {
    /// Forward speed, metres per frame (the constant-speed path; unused with a `drive`).
    pub speed: f64,
    /// Lateral offset at the sway's zero, metres.
    pub x0: f64,
    /// `[amplitude, angular frequency (rad/frame), phase]` of the lateral sway (metres;
    /// constant-speed path only — a `drive` has its own wander).
    pub sway: [f64; 3],
    /// Extra yaw oscillation (radians), added to the heading along the path.
    pub yaw: [f64; 3],
    /// Pitch oscillation (radians).
    pub pitch: [f64; 3],
    /// Roll oscillation (radians).
    pub roll: [f64; 3],
    /// Vertical bounce (metres).
    pub bounce: [f64; 3],
    /// `None`: constant speed `speed` ([`SpeedProfile::Constant`]). `Some`: the varied drive
    /// of [`SpeedProfile::Varied`], which replaces `speed` and `sway`; the oscillations `yaw`,
    /// `pitch`, `roll`, `bounce` then advance with the distance travelled, by one unit of
    /// their phase per [`VARIED_OSCILLATION_METRES`] metres, instead of per frame.
    pub drive: Option<VariedDrive>,
}

fn osc(p: [f64; 3], t: f64) -> f64 {
    p[0] * (p[1] * t + p[2]).sin()
}

fn rig_rotation(yaw: f64, pitch: f64, roll: f64) -> UnitQuaternion<f64> {
    let ry = euler_to_matrix(0.0, yaw, 0.0);
    let rx = euler_to_matrix(pitch, 0.0, 0.0);
    let rz = euler_to_matrix(0.0, 0.0, roll);
    let r: Matrix3<f64> = ry * rx * rz;
    UnitQuaternion::from_matrix(&r)
}

impl CameraPath {
    /// Left-camera-to-world transform at time `t` (frames).
    ///
    /// Constant speed (`drive = None`): position `(x0 + sway(t), bounce(t), speed·t)`,
    /// rotation `Ry(heading + yaw(t))·Rx(pitch(t))·Rz(roll(t))` with
    /// `heading = atan(sway'(t)/speed)`.
    ///
    /// Varied drive: with `s = drive.distance(t)` (metres along z) and
    /// `τ = s / VARIED_OSCILLATION_METRES`, position `(x0 + w(s), bounce(τ), s)` with the
    /// wander `w(s) = a·sin(f·s + φ)`, rotation `Ry(heading + yaw(τ))·Rx(pitch(τ))·Rz(roll(τ))`
    /// with `heading = atan(w'(s))`, the direction the rig drives in. Where the rig stands
    /// still (`s` unchanged) its pose is unchanged, bit for bit.
    pub fn pose(&self, t: f64) -> Isometry3<f64> {
        if let Some(d) = &self.drive {
            let s = d.distance(t);
            let [a, f, phase] = d.wander;
            let x = self.x0 + a * (f * s + phase).sin();
            let heading = (a * f * (f * s + phase).cos()).atan();
            let tau = s / VARIED_OSCILLATION_METRES;
            let yaw = heading + osc(self.yaw, tau);
            let rot = rig_rotation(yaw, osc(self.pitch, tau), osc(self.roll, tau));
            return Isometry3::from_parts(Translation3::new(x, osc(self.bounce, tau), s), rot);
        }
        let x = self.x0 + osc(self.sway, t);
        let dx = self.sway[0] * self.sway[1] * (self.sway[1] * t + self.sway[2]).cos();
        let heading = dx.atan2(self.speed);
        let yaw = heading + osc(self.yaw, t);
        let rot = rig_rotation(yaw, osc(self.pitch, t), osc(self.roll, t));
        Isometry3::from_parts(
            Translation3::new(x, osc(self.bounce, t), self.speed * t),
            rot,
        )
    }

    /// The fastest forward speed of the path, metres per frame (`speed` at constant speed).
    pub fn max_speed(&self) -> f64 {
        self.drive
            .as_ref()
            .map_or(self.speed, VariedDrive::max_speed)
    }
}

/// Top forward speed of a [`VariedDrive`], metres per frame: with the heading wander and the
/// bounce, a camera moves at most `1.98·1.005 < 2` m between two frames.
pub const VARIED_MAX_SPEED: f64 = 1.98;
/// Slowest cruising speed of a [`VariedDrive`] (other than its stops), metres per frame.
pub const VARIED_MIN_CRUISE: f64 = 0.1;
/// Largest acceleration and braking of a [`VariedDrive`], metres per frame².
pub const VARIED_MAX_ACCEL: f64 = 0.15;
/// Probability that a [`VariedDrive`] has a stop.
pub const VARIED_STOP_PROBABILITY: f64 = 0.35;
/// Largest heading amplitude of a [`VariedDrive`]'s wander, radians (5.5°).
pub const VARIED_MAX_HEADING: f64 = 5.5 * std::f64::consts::PI / 180.0;
/// Largest lateral amplitude of a [`VariedDrive`]'s wander, metres (the rig stays in its
/// lane: `|x| ≤ 0.3 + 0.9` m from the lane's centre).
pub const VARIED_MAX_LATERAL: f64 = 0.9;
/// Largest rate of turn of a [`VariedDrive`]'s wander, radians per metre (0.6°/m, so at most
/// 1.19°/frame at the top speed, plus the small yaw oscillation).
pub const VARIED_MAX_TURN_PER_METRE: f64 = 0.6 * std::f64::consts::PI / 180.0;
/// Metres of a [`VariedDrive`] per unit of the oscillations' phase (one constant-speed frame):
/// at the top speed the rig shakes as fast per frame as a constant-speed rig does.
pub const VARIED_OSCILLATION_METRES: f64 = 2.0;
/// Fewest frames a [`VariedDrive`] is planned for (a pair's scene of 2 frames still gets a
/// whole drive, of which it shows the first frame pair — or `k` of them, frame-skipped).
pub const VARIED_MIN_KNOTS: usize = 24;

/// The forward motion and heading wander of a [`SpeedProfile::Varied`] rig: speeds at integer
/// frames (knots), linear in between (constant acceleration within each frame), so the
/// distance is a piecewise quadratic, closed-form function of time.
#[derive(Clone, Debug, PartialEq)]
pub struct VariedDrive {
    /// Forward speed (along world z) at frame `n = 0, 1, …`, metres per frame, in
    /// `[0, VARIED_MAX_SPEED]`; consecutive knots differ by at most `VARIED_MAX_ACCEL`.
    /// After the last knot the speed stays at its value.
    pub speeds: Vec<f64>,
    /// Distance along z at frame `n`, metres: `distances[0] = 0`,
    /// `distances[n+1] = distances[n] + (speeds[n] + speeds[n+1]) / 2`.
    pub distances: Vec<f64>,
    /// The lateral wander `[a (metres), f (radians per metre), φ]`: offset `a·sin(f·s + φ)` at
    /// distance `s`, heading `atan(a·f·cos(f·s + φ))`.
    pub wander: [f64; 3],
}

impl VariedDrive {
    /// Distance travelled along z by time `t` (frames), metres: `∫₀ᵗ v`, with `v` linear
    /// between the knots (before 0 and after the last knot: the end speeds). At a frame `n`
    /// it is `distances[n]` exactly.
    pub fn distance(&self, t: f64) -> f64 {
        let last = self.speeds.len() - 1;
        if t <= 0.0 {
            return self.speeds[0] * t;
        }
        if t >= last as f64 {
            return self.distances[last] + self.speeds[last] * (t - last as f64);
        }
        let n = (t.floor() as usize).min(last - 1);
        let u = t - n as f64;
        let (v0, v1) = (self.speeds[n], self.speeds[n + 1]);
        if u == 0.0 {
            return self.distances[n];
        }
        self.distances[n] + v0 * u + 0.5 * (v1 - v0) * u * u
    }

    /// Forward speed at time `t` (frames), metres per frame (linear between the knots).
    pub fn speed(&self, t: f64) -> f64 {
        let last = self.speeds.len() - 1;
        if t <= 0.0 {
            return self.speeds[0];
        }
        if t >= last as f64 {
            return self.speeds[last];
        }
        let n = (t.floor() as usize).min(last - 1);
        let u = t - n as f64;
        self.speeds[n] + (self.speeds[n + 1] - self.speeds[n]) * u
    }

    /// The fastest knot speed, metres per frame.
    pub fn max_speed(&self) -> f64 {
        self.speeds.iter().copied().fold(0.0, f64::max)
    }

    /// A random drive of `knots` frames (at least 2) drawn from `rng`:
    ///
    /// - the wanted speed is piecewise constant: segments of 3–10 frames, each at a speed
    ///   drawn uniformly from `[VARIED_MIN_CRUISE, VARIED_MAX_SPEED]`;
    /// - with probability [`VARIED_STOP_PROBABILITY`] a stop: the wanted speed is 0 at
    ///   `d + 1` consecutive knots (`d` in 3..=8 frame pairs standing still), starting at frame
    ///   0 with probability 1/3 (the rig sets off from rest), otherwise anywhere after it;
    /// - the speeds are the wanted ones limited by an acceleration `a⁺` (drawn from
    ///   0.04–0.15 m/frame²; a forward pass `v[n] ≤ v[n−1] + a⁺`) and a braking `a⁻`
    ///   (0.05–0.15 m/frame²; a backward pass `v[n] ≤ v[n+1] + a⁻`, so the rig brakes in time
    ///   for a stop or a slower segment): cruising, accelerating and braking segments with
    ///   continuous speed;
    /// - the heading amplitude `A` is drawn from 0.5°–5.5°, the wander's frequency `f` from
    ///   `[tan A / VARIED_MAX_LATERAL, min(VARIED_MAX_TURN_PER_METRE / tan A, 0.15)]` rad/m
    ///   (wavelengths ≥ 42 m), `a = tan A / f`, and a uniform phase.
    pub fn random(rng: &mut ChaCha8Rng, knots: usize) -> VariedDrive {
        let n = knots.max(2);
        let a_up = rng.gen_range(0.04..=VARIED_MAX_ACCEL);
        let a_down = rng.gen_range(0.05..=VARIED_MAX_ACCEL);
        let mut want = vec![0.0; n];
        let mut i = 0;
        while i < n {
            let len = rng.gen_range(3..=10usize);
            let target = rng.gen_range(VARIED_MIN_CRUISE..=VARIED_MAX_SPEED);
            for w in want.iter_mut().skip(i).take(len) {
                *w = target;
            }
            i += len;
        }
        if rng.gen_bool(VARIED_STOP_PROBABILITY) {
            let d = rng.gen_range(3..=8usize).min(n - 1);
            let start = if rng.gen_bool(1.0 / 3.0) {
                0
            } else {
                rng.gen_range(1..=(n - 1 - d).max(1))
            };
            for w in want.iter_mut().skip(start).take(d + 1) {
                *w = 0.0;
            }
        }
        let mut speeds = want;
        for i in 1..n {
            speeds[i] = speeds[i].min(speeds[i - 1] + a_up);
        }
        for i in (0..n - 1).rev() {
            speeds[i] = speeds[i].min(speeds[i + 1] + a_down);
        }
        let mut distances = vec![0.0; n];
        for i in 1..n {
            distances[i] = distances[i - 1] + 0.5 * (speeds[i - 1] + speeds[i]);
        }
        let heading = rng.gen_range(0.5f64..=5.5).to_radians();
        let tan = heading.tan();
        let f_lo = tan / VARIED_MAX_LATERAL;
        let f_hi = (VARIED_MAX_TURN_PER_METRE / tan).min(0.15).max(f_lo);
        let f = rng.gen_range(f_lo..=f_hi);
        let wander = [tan / f, f, rng.gen_range(0.0..std::f64::consts::TAU)];
        VariedDrive {
            speeds,
            distances,
            wander,
        }
    }
}

/// The random stream of a scene's [`VariedDrive`]: the scene stream's seed, stream number with
/// bit 63 set, and position — so drawing the drive leaves `rng` untouched.
fn drive_rng(rng: &ChaCha8Rng) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::from_seed(rng.get_seed());
    r.set_stream(rng.get_stream() ^ (1 << 63));
    r.set_word_pos(rng.get_word_pos());
    r
}

/// A complete scene.
#[derive(Clone, Debug)]
pub struct Scene {
    /// All boxes, static and moving.
    pub boxes: Vec<BoxShape>,
    /// The moving cars (ids 1..=n in order).
    pub objects: Vec<MovingObject>,
    /// The rig's path.
    pub camera: CameraPath,
    /// Road material (coordinates: world x, z).
    pub road: Material,
    /// Seed of the sky's clouds.
    pub sky_seed: u32,
}

impl Scene {
    /// Owner-to-world transform of `owner` (0 = static: identity) at time `t`.
    pub fn owner_pose(&self, owner: u16, t: f64) -> Isometry3<f64> {
        if owner == 0 {
            Isometry3::identity()
        } else {
            self.objects[owner as usize - 1].trajectory.pose(t)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Random construction.

fn jitter(rng: &mut ChaCha8Rng, c: Rgb, amount: f64) -> Rgb {
    let s = 1.0 + rng.gen_range(-amount..amount);
    [
        (c[0] * s + rng.gen_range(-0.03..0.03)).clamp(0.02, 0.95),
        (c[1] * s + rng.gen_range(-0.03..0.03)).clamp(0.02, 0.95),
        (c[2] * s + rng.gen_range(-0.03..0.03)).clamp(0.02, 0.95),
    ]
}

fn facade_material(rng: &mut ChaCha8Rng) -> Material {
    let spacing = rng.gen_range(2.4..3.6);
    let offset = rng.gen_range(0.0..spacing);
    let seed = rng.r#gen();
    if rng.gen_bool(0.4) {
        let base = jitter(rng, [0.55, 0.27, 0.18], 0.25);
        Material {
            pattern: Pattern::Bricks {
                window_spacing: spacing,
                window_offset: offset,
            },
            base,
            alt: jitter(rng, [0.85, 0.83, 0.78], 0.1),
            seed,
        }
    } else {
        const PLASTER: [Rgb; 6] = [
            [0.82, 0.76, 0.62],
            [0.70, 0.72, 0.74],
            [0.86, 0.62, 0.46],
            [0.62, 0.70, 0.58],
            [0.90, 0.86, 0.80],
            [0.55, 0.58, 0.70],
        ];
        let pick = *PLASTER.choose(rng).expect("non-empty");
        let base = jitter(rng, pick, 0.12);
        let alt = if rng.gen_bool(0.5) {
            [0.92, 0.92, 0.90]
        } else {
            [0.25, 0.22, 0.20]
        };
        Material {
            pattern: Pattern::Plaster {
                window_spacing: spacing,
                window_offset: offset,
            },
            base,
            alt,
            seed,
        }
    }
}

fn car_paint(rng: &mut ChaCha8Rng) -> Rgb {
    const PAINT: [Rgb; 8] = [
        [0.70, 0.08, 0.07],
        [0.10, 0.22, 0.60],
        [0.88, 0.88, 0.86],
        [0.12, 0.12, 0.13],
        [0.62, 0.64, 0.67],
        [0.85, 0.70, 0.10],
        [0.12, 0.42, 0.20],
        [0.45, 0.25, 0.12],
    ];
    let pick = *PAINT.choose(rng).expect("non-empty");
    jitter(rng, pick, 0.1)
}

/// Distance from either end of a car's body to the nearer wheel axle, metres.
pub const CAR_WHEEL_INSET: f64 = 0.8;
/// Radius of a car's wheels (half the height and length of a wheel box), metres.
pub const CAR_WHEEL_RADIUS: f64 = 0.32;
/// Height of a car body's lower face above the road, metres.
pub const CAR_BODY_CLEARANCE: f64 = 0.28;
/// Centre of a car's cabin along the car, as a fraction of the car's length (negative =
/// behind the body's centre).
pub const CAR_CABIN_CENTRE: f64 = -0.15;
/// Half length of a car's cabin as a fraction of the car's length.
pub const CAR_CABIN_HALF: f64 = 0.27;

/// The boxes of a car in its own frame (origin on the ground at the car's centre, +z forward,
/// y down): body, cabin and four wheels. `detailed` chooses the detailed car patterns
/// ([`Pattern::CarBody`], [`Pattern::CarCabin`], [`Pattern::CarWheel`]) over the flat ones;
/// both draw the same random numbers, so the geometry does not depend on it.
fn car_boxes(
    rng: &mut ChaCha8Rng,
    owner: u16,
    car_to_owner: Isometry3<f64>,
    detailed: bool,
) -> Vec<BoxShape> {
    let len = rng.gen_range(3.9..4.7);
    let wid = rng.gen_range(1.7..1.9);
    let body_half = Vector3::new(0.5 * wid, 0.44, 0.5 * len);
    let cabin_half = Vector3::new(0.5 * wid - 0.1, 0.30, CAR_CABIN_HALF * len);
    let wheel_half = Vector3::new(0.12, CAR_WHEEL_RADIUS, CAR_WHEEL_RADIUS);
    let paint = Material {
        pattern: if detailed {
            Pattern::CarBody {
                half: body_half.into(),
            }
        } else {
            Pattern::Paint
        },
        base: car_paint(rng),
        alt: [0.07, 0.07, 0.08],
        seed: rng.r#gen(),
    };
    let glass = if detailed {
        Material {
            pattern: Pattern::CarCabin {
                half: cabin_half.into(),
                car_length: len,
            },
            base: paint.base,
            alt: [0.07, 0.07, 0.08],
            seed: rng.r#gen(),
        }
    } else {
        Material {
            pattern: Pattern::Glass,
            base: [0.12, 0.14, 0.17],
            alt: paint.base,
            seed: rng.r#gen(),
        }
    };
    let tyre = Material {
        pattern: if detailed {
            Pattern::CarWheel {
                half: wheel_half.into(),
            }
        } else {
            Pattern::Metal
        },
        base: [0.07, 0.07, 0.07],
        alt: [0.30, 0.30, 0.30],
        seed: rng.r#gen(),
    };
    let place = |c: Vector3<f64>| car_to_owner * Isometry3::translation(c.x, c.y, c.z);
    let mut out = vec![
        BoxShape {
            owner,
            box_to_owner: place(Vector3::new(0.0, -0.72, 0.0)),
            half: body_half,
            material: paint,
        },
        BoxShape {
            owner,
            box_to_owner: place(Vector3::new(0.0, -1.45, CAR_CABIN_CENTRE * len)),
            half: cabin_half,
            material: glass,
        },
    ];
    for sx in [-1.0, 1.0] {
        for sz in [-1.0, 1.0] {
            out.push(BoxShape {
                owner,
                box_to_owner: place(Vector3::new(
                    sx * (0.5 * wid - 0.08),
                    -CAR_WHEEL_RADIUS,
                    sz * (0.5 * len - CAR_WHEEL_INSET),
                )),
                half: wheel_half,
                material: tyre,
            });
        }
    }
    out
}

/// The body centre of a car, in its own frame.
pub const CAR_CENTRE: Vector3<f64> = Vector3::new(0.0, -0.72, 0.0);

fn static_box(x: (f64, f64), y: (f64, f64), z: (f64, f64), material: Material) -> BoxShape {
    BoxShape {
        owner: 0,
        box_to_owner: Isometry3::translation(
            0.5 * (x.0 + x.1),
            0.5 * (y.0 + y.1),
            0.5 * (z.0 + z.1),
        ),
        half: Vector3::new(0.5 * (x.1 - x.0), 0.5 * (y.1 - y.0), 0.5 * (z.1 - z.0)),
        material,
    }
}

/// Whether `[z0, z1]` overlaps a side street (with a margin).
fn in_street(streets: &[f64], z0: f64, z1: f64, margin: f64) -> bool {
    streets
        .iter()
        .any(|&s| z1 > s - 6.0 - margin && z0 < s + 6.0 + margin)
}

impl Scene {
    /// A random street scene for `frames` frames, drawn from `rng` within `cfg`'s ranges.
    pub fn random(cfg: &SynthConfig, rng: &mut ChaCha8Rng, frames: usize) -> Scene {
        let g = CAMERA_HEIGHT;
        let lw = LANE_WIDTH;
        let speed = rng.gen_range(cfg.camera_speed.0..=cfg.camera_speed.1);
        let drive = match cfg.speed_profile {
            SpeedProfile::Constant => None,
            SpeedProfile::Varied => Some(VariedDrive::random(
                &mut drive_rng(rng),
                frames.max(VARIED_MIN_KNOTS),
            )),
        };
        // The street reaches 110 m beyond where the rig is at the last frame.
        let travel = match &drive {
            None => speed * (frames.max(2) - 1) as f64,
            Some(d) => d.distance((frames.max(2) - 1) as f64),
        };
        let (z_min, z_max) = (-15.0, travel + 110.0);
        let camera = CameraPath {
            speed,
            x0: rng.gen_range(-0.3..0.3),
            sway: [
                rng.gen_range(0.0..0.5),
                rng.gen_range(0.03..0.1),
                rng.gen_range(0.0..std::f64::consts::TAU),
            ],
            yaw: [
                rng.gen_range(0.0..cfg.max_rotation),
                rng.gen_range(0.1..0.3),
                rng.gen_range(0.0..std::f64::consts::TAU),
            ],
            pitch: [
                rng.gen_range(0.0..0.5 * cfg.max_rotation),
                rng.gen_range(0.2..0.6),
                rng.gen_range(0.0..std::f64::consts::TAU),
            ],
            roll: [
                rng.gen_range(0.0..0.3 * cfg.max_rotation),
                rng.gen_range(0.2..0.6),
                rng.gen_range(0.0..std::f64::consts::TAU),
            ],
            bounce: [
                rng.gen_range(0.0..0.02),
                rng.gen_range(0.5..1.2),
                rng.gen_range(0.0..std::f64::consts::TAU),
            ],
            drive,
        };
        // Cars driving ahead are at least as fast as the rig ever is (never caught up with).
        let ahead_speed = camera.max_speed();

        // Moving cars: kinds, and a side street for each crossing or turning car.
        let n_moving = rng.gen_range(cfg.min_moving..=cfg.max_moving.max(cfg.min_moving));
        const ALL_KINDS: [MotionKind; 4] = [
            MotionKind::Ahead,
            MotionKind::Oncoming,
            MotionKind::Crossing,
            MotionKind::Turning,
        ];
        let mut kinds: Vec<MotionKind> = match &cfg.mover_weights {
            None => {
                let mut kinds = ALL_KINDS.to_vec();
                kinds.shuffle(rng);
                kinds.into_iter().cycle().take(n_moving).collect()
            }
            Some(w) => {
                let w = w.as_array();
                let total: f64 = w.iter().sum();
                (0..n_moving)
                    .map(|_| {
                        let mut x = rng.gen_range(0.0..total);
                        let mut pick = MotionKind::Ahead;
                        for (k, wk) in ALL_KINDS.iter().zip(w) {
                            if wk > 0.0 {
                                pick = *k;
                                if x < wk {
                                    break;
                                }
                                x -= wk;
                            }
                        }
                        pick
                    })
                    .collect()
            }
        };
        kinds.sort_by_key(|k| *k as u8);
        let mut streets: Vec<f64> = Vec::new();
        for k in &kinds {
            if matches!(k, MotionKind::Crossing | MotionKind::Turning) {
                for _ in 0..20 {
                    let z = rng.gen_range(10.0..28.0);
                    if streets.iter().all(|s| (s - z).abs() > 16.0) {
                        streets.push(z);
                        break;
                    }
                }
            }
        }
        // The side streets of the crossing and turning cars, shared when weighted kinds ask for
        // more such cars than streets were found.
        let mover_streets = streets.clone();
        // A few extra side streets / gaps further away.
        let mut z = 45.0;
        while z < z_max {
            if rng.gen_bool(0.4) && streets.iter().all(|s| (s - z).abs() > 16.0) {
                streets.push(z);
            }
            z += rng.gen_range(25.0..60.0);
        }

        let xr = 0.5 * lw + PARKING_WIDTH;
        let xl = -1.5 * lw - PARKING_WIDTH;
        let sw_r = rng.gen_range(2.5..4.5);
        let sw_l = rng.gen_range(2.5..4.5);
        let (facade_r, facade_l) = (xr + sw_r, xl - sw_l);
        let mut boxes = Vec::new();
        let paving = Material {
            pattern: Pattern::Paving,
            base: jitter(rng, [0.62, 0.60, 0.56], 0.1),
            alt: [0.30, 0.29, 0.28],
            seed: rng.r#gen(),
        };
        // Sidewalks (kerb 15 cm), cut at side streets.
        let mut cuts: Vec<f64> = streets.clone();
        cuts.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
        let mut z0 = z_min;
        for &s in cuts.iter().chain(std::iter::once(&(z_max + 1e3))) {
            let z1 = (s - 6.0).min(z_max);
            if z1 > z0 {
                boxes.push(static_box(
                    (xr, facade_r + 0.5),
                    (g - 0.15, g + 0.1),
                    (z0, z1),
                    paving,
                ));
                boxes.push(static_box(
                    (facade_l - 0.5, xl),
                    (g - 0.15, g + 0.1),
                    (z0, z1),
                    paving,
                ));
            }
            z0 = s + 6.0;
            if z0 > z_max {
                break;
            }
        }
        // Facades: a front row along each sidewalk and a taller back row behind side streets.
        for (side, facade) in [(1.0, facade_r), (-1.0, facade_l)] {
            let mut z = z_min;
            while z < z_max {
                let len = rng.gen_range(6.0..22.0);
                let (mut a, mut b) = (z, z + len);
                if in_street(&streets, a, b, 0.0) {
                    // Clip the building at the street and continue after it.
                    let s = streets
                        .iter()
                        .copied()
                        .filter(|&s| b > s - 6.0 && a < s + 6.0)
                        .fold(f64::INFINITY, f64::min);
                    if a < s - 6.0 {
                        b = s - 6.0;
                    } else {
                        z = s + 6.0;
                        continue;
                    }
                }
                if b - a > 2.0 {
                    let height = rng.gen_range(7.0..26.0);
                    let depth = rng.gen_range(8.0..16.0);
                    let x = if side > 0.0 {
                        (facade, facade + depth)
                    } else {
                        (facade - depth, facade)
                    };
                    let m = facade_material(rng);
                    boxes.push(static_box(x, (g - height, g + 0.1), (a, b), m));
                }
                a = b;
                let gap = if rng.gen_bool(0.6) {
                    0.0
                } else {
                    rng.gen_range(1.0..4.0)
                };
                z = a + gap;
            }
            let back = facade + side * 28.0;
            let mut z = z_min;
            while z < z_max {
                let len = rng.gen_range(15.0..40.0);
                let height = rng.gen_range(18.0..40.0);
                let x = if side > 0.0 {
                    (back, back + 15.0)
                } else {
                    (back - 15.0, back)
                };
                let m = facade_material(rng);
                boxes.push(static_box(x, (g - height, g + 0.1), (z, z + len), m));
                z += len;
            }
        }
        // Poles near the kerbs.
        let pole = Material {
            pattern: Pattern::Metal,
            base: [0.42, 0.44, 0.45],
            alt: [0.75, 0.75, 0.72],
            seed: rng.r#gen(),
        };
        for x in [xr + 0.4, xl - 0.4] {
            let mut z = z_min + rng.gen_range(0.0..20.0);
            while z < z_max {
                if !in_street(&streets, z - 1.0, z + 1.0, 0.0) {
                    let h = rng.gen_range(3.5..6.5);
                    boxes.push(static_box(
                        (x - 0.07, x + 0.07),
                        (g - 0.15 - h, g - 0.14),
                        (z - 0.07, z + 0.07),
                        pole,
                    ));
                }
                z += rng.gen_range(12.0..30.0);
            }
        }
        // Parked cars in both parking strips (static, id 0).
        let mut parked: Vec<Vector3<f64>> = Vec::new();
        for x in [xr - 1.15, xl + 1.15] {
            let mut z = z_min + rng.gen_range(0.0..6.0);
            while z < z_max {
                if rng.gen_bool(0.55) && !in_street(&streets, z - 3.0, z + 3.0, 0.0) {
                    let p = Vector3::new(x + rng.gen_range(-0.15..0.15), g, z);
                    let yaw = rng.gen_range(-0.04..0.04)
                        + if rng.gen_bool(0.5) {
                            0.0
                        } else {
                            std::f64::consts::PI
                        };
                    boxes.extend(car_boxes(rng, 0, iso(p, yaw), cfg.car_texture));
                    parked.push(p);
                }
                z += rng.gen_range(5.5..11.0);
            }
        }

        let road = Material {
            pattern: Pattern::Road { lane_width: lw },
            base: jitter(rng, [0.34, 0.34, 0.35], 0.12),
            alt: [0.86, 0.86, 0.82],
            seed: rng.r#gen(),
        };
        let sky_seed: u32 = rng.r#gen();

        // Moving cars, placed relative to the camera at t = 0, kept apart, and visible.
        let cam0 = camera.pose(0.0);
        let mut objects = Vec::new();
        let mut placed: Vec<Vector3<f64>> = Vec::new();
        let mut street_iter = streets.clone().into_iter();
        let mut n_side = 0;
        let vs = cfg.mover_speed_scale;
        for kind in kinds {
            let street = if matches!(kind, MotionKind::Crossing | MotionKind::Turning) {
                n_side += 1;
                if cfg.mover_weights.is_some() && !mover_streets.is_empty() {
                    Some(mover_streets[(n_side - 1) % mover_streets.len()])
                } else {
                    street_iter.next()
                }
            } else {
                None
            };
            let mut chosen = None;
            for _ in 0..50 {
                let traj = match kind {
                    MotionKind::Ahead => {
                        let z = rng.gen_range(7.0..22.0);
                        let v = ahead_speed * rng.gen_range(1.0..1.35) * vs;
                        Trajectory::Linear {
                            start: Vector3::new(rng.gen_range(-0.3..0.3), g, z),
                            velocity: Vector3::new(0.0, 0.0, v),
                            yaw: 0.0,
                        }
                    }
                    MotionKind::Oncoming => {
                        let z = rng.gen_range(9.0..35.0);
                        let v = rng.gen_range(0.5..1.4) * vs;
                        Trajectory::Linear {
                            start: Vector3::new(-lw + rng.gen_range(-0.3..0.3), g, z),
                            velocity: Vector3::new(0.0, 0.0, -v),
                            yaw: std::f64::consts::PI,
                        }
                    }
                    MotionKind::Crossing => {
                        let z = street.unwrap_or(20.0) + rng.gen_range(-2.0..2.0);
                        let dir = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
                        let v = rng.gen_range(0.3..0.9) * vs;
                        Trajectory::Linear {
                            start: Vector3::new(rng.gen_range(-7.0..4.0), g, z),
                            velocity: Vector3::new(dir * v, 0.0, 0.0),
                            yaw: dir * std::f64::consts::FRAC_PI_2,
                        }
                    }
                    MotionKind::Turning => {
                        let zs = street.unwrap_or(20.0);
                        let from_oncoming = rng.gen_bool(0.5);
                        let (x0, yaw0) = if from_oncoming {
                            (-lw, std::f64::consts::PI)
                        } else {
                            (0.0, 0.0)
                        };
                        let p0 = Vector3::new(
                            x0 + rng.gen_range(-0.3..0.3),
                            g,
                            zs + rng.gen_range(-5.0..3.0),
                        );
                        let omega: f64 =
                            rng.gen_range(0.04..0.10) * if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
                        let v = rng.gen_range(0.3..0.8) * vs;
                        let radius = v / omega.abs();
                        let yaw = yaw0 + rng.gen_range(-0.4..0.4);
                        let angle0 = if omega >= 0.0 {
                            -yaw
                        } else {
                            std::f64::consts::PI - yaw
                        };
                        let centre =
                            p0 - Vector3::new(radius * angle0.cos(), 0.0, radius * angle0.sin());
                        Trajectory::Arc {
                            centre,
                            radius,
                            angle0,
                            omega,
                        }
                    }
                };
                let p = traj.pose(0.0).translation.vector;
                let apart = placed.iter().chain(&parked).all(|q| {
                    let d = p - q;
                    (d.x * d.x + d.z * d.z).sqrt() > 5.5
                });
                // Centre in front of the camera and inside the horizontal field of view.
                let pc = cam0.inverse_transform_point(&(p + CAR_CENTRE).into());
                let in_view = pc.z > 6.0 && (pc.x / pc.z).abs() < cfg.fov_half_tan();
                if apart && in_view {
                    // The centre must be seen (not hidden by a parked or earlier car).
                    let id = objects.len() as u16 + 1;
                    let car = car_boxes(rng, id, Isometry3::identity(), cfg.car_texture);
                    let mut trial = Scene {
                        boxes: boxes.clone(),
                        objects: objects.clone(),
                        camera: camera.clone(),
                        road,
                        sky_seed,
                    };
                    trial.boxes.extend(car.iter().cloned());
                    trial.objects.push(MovingObject {
                        id,
                        kind,
                        trajectory: traj.clone(),
                        centre: CAR_CENTRE,
                    });
                    if centre_visible(&trial, &cfg.rig(), id) {
                        chosen = Some((trial.objects.pop().expect("pushed"), car));
                        break;
                    }
                }
            }
            if let Some((object, car)) = chosen {
                placed.push(object.trajectory.pose(0.0).translation.vector);
                boxes.extend(car);
                objects.push(object);
            }
        }
        Scene {
            boxes,
            objects,
            camera,
            road,
            sky_seed,
        }
    }
}
