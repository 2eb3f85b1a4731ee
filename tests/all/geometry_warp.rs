//! Warping (the engine's fused `flow_warp`, as the geometry uses it), the forward–backward
//! validity mask, pyramids, and a synthetic textured-plane scene tying rigid flow and warping
//! together. PyTorch vectors: `fb_mask.json` (the `grid_sample`/`flow_warp` vectors are the
//! kernels' tests).

use nalgebra::{Matrix3, Point3, Vector3};
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::geometry::{
    Intrinsics, MaskConfig, PrincipalPointRule, forward_backward_check, intrinsics_from_k,
    intrinsics_pyramid, k_tensor, pose_vec_to_isometry, pyramid, rigid_flow, validity_mask, warp,
};
use resflow::tensor::{GradcheckOptions, Tensor, gradcheck};

// ----- fixture helpers -------------------------------------------------------------------

use super::tensor_common;
use tensor_common::{allclose as assert_close, data_of as values, fixture_case, t32};

// ----- warp gradients and identities -----------------------------------------------------

/// A flow `(1,2,H,W)` whose sample points `p + F(p)` are `integer + frac` with the integer in
/// `[1, W−3]` (resp. `[1, H−3]`) and `frac ∈ [0.2, 0.8]`: away from integer coordinates (the
/// kinks of bilinear interpolation) and from the borders (where taps leave the image), so
/// central differences with ε = 1e-6 never cross a kink.
fn interior_flow(h: usize, w: usize) -> impl Strategy<Value = Vec<f64>> {
    let n = h * w;
    (
        proptest::collection::vec((1..w - 2, 0.2f64..0.8), n),
        proptest::collection::vec((1..h - 2, 0.2f64..0.8), n),
    )
        .prop_map(move |(xs, ys)| {
            let mut f = vec![0.0; 2 * n];
            for p in 0..n {
                let (u, v) = ((p % w) as f64, (p / w) as f64);
                f[p] = xs[p].0 as f64 + xs[p].1 - u;
                f[n + p] = ys[p].0 as f64 + ys[p].1 - v;
            }
            f
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 16, ..ProptestConfig::default() })]

    #[test]
    fn warp_gradient_wrt_image_and_flow(img in proptest::collection::vec(-1.0f64..1.0, 2 * 5 * 6),
                                        flow in interior_flow(5, 6)) {
        let img = Tensor::from_vec(img, &[1, 2, 5, 6]);
        let flow = Tensor::from_vec(flow, &[1, 2, 5, 6]);
        gradcheck(|i| warp(&i[0], &i[1]), &[img, flow], &GradcheckOptions::default()).unwrap();
    }

    #[test]
    fn warp_is_adjoint_in_the_image(seed in 0u64..1000) {
        // ⟨warp(x), y⟩ = ⟨x, warpᵀ(y)⟩ with warpᵀ(y) = ∂/∂x Σ y ⊙ warp(x) from backward; flows
        // in [−3, 3] px so that some samples fall outside the image (zeros padding).
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = Tensor::<f64>::rand_uniform(&[2, 3, 6, 7], -1.0, 1.0, &mut rng);
        let y = Tensor::<f64>::rand_uniform(&[2, 3, 6, 7], -1.0, 1.0, &mut rng);
        let flow = Tensor::<f64>::rand_uniform(&[2, 2, 6, 7], -3.0, 3.0, &mut rng);
        let xl = x.detach().requires_grad();
        let wx = warp(&xl, &flow);
        let lhs: f64 = wx.data().iter().zip(y.data()).map(|(a, b)| a * b).sum();
        wx.backward_with(y.clone());
        let wty = xl.grad().unwrap();
        let rhs: f64 = x.data().iter().zip(wty.data()).map(|(a, b)| a * b).sum();
        prop_assert!((lhs - rhs).abs() <= 1e-12 * (1.0 + lhs.abs()), "{} vs {}", lhs, rhs);
    }
}

#[test]
fn zero_flow_warp_is_identity() {
    // Sampling exactly at pixel centres reads each pixel with weight 1 — the identity on the
    // interior and (align_corners = True) on the border pixels too.
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let x = Tensor::<f64>::rand_uniform(&[2, 3, 7, 9], -1.0, 1.0, &mut rng);
    let y = warp(&x, &Tensor::zeros(&[2, 2, 7, 9]));
    assert_eq!(y.to_vec(), x.to_vec());
    let x32 = x.cast::<f32>();
    assert_eq!(
        warp(&x32, &Tensor::zeros(&[2, 2, 7, 9])).to_vec(),
        x32.to_vec()
    );
}

// ----- synthetic scene -------------------------------------------------------------------

/// A textured slanted plane `n·X = d` seen by a camera at `t` and after the motion `pose`.
struct PlaneScene {
    k: Intrinsics,
    normal: Vector3<f64>,
    d: f64,
    pose: [f64; 6],
    h: usize,
    w: usize,
}

impl PlaneScene {
    fn texture(p: &Point3<f64>) -> [f64; 3] {
        [
            0.5 + 0.25 * (1.9 * p.x + 0.7 * p.y).sin(),
            0.5 + 0.2 * (1.3 * p.y - 1.1 * p.x).cos(),
            0.4 + 0.15 * (0.9 * p.x + 1.6 * p.z).sin() + 0.1 * (1.4 * p.y).cos(),
        ]
    }

    /// Image `(1,3,H,W)` and depth `(1,1,H,W)` of the camera with pose `X_cam = R·X_t + t`.
    fn render(&self, moved: bool) -> (Tensor<f64>, Tensor<f64>) {
        let iso = if moved {
            pose_vec_to_isometry(&self.pose)
        } else {
            pose_vec_to_isometry(&[0.0; 6])
        };
        let inv = iso.inverse(); // camera → frame-t coordinates
        let kinv: Matrix3<f64> = self.k.matrix().try_inverse().unwrap();
        let centre = inv * Point3::origin();
        let (h, w) = (self.h, self.w);
        let mut img = vec![0.0; 3 * h * w];
        let mut depth = vec![0.0; h * w];
        for v in 0..h {
            for u in 0..w {
                let ray_cam = kinv * Vector3::new(u as f64, v as f64, 1.0); // z = 1
                let dir = inv.rotation * ray_cam;
                let lambda = (self.d - self.normal.dot(&centre.coords)) / self.normal.dot(&dir);
                let x = centre + lambda * dir;
                let c = Self::texture(&x);
                for ch in 0..3 {
                    img[ch * h * w + v * w + u] = c[ch];
                }
                depth[v * w + u] = lambda; // ray_cam has z = 1, so λ is the camera depth
            }
        }
        (
            Tensor::from_vec(img, &[1, 3, h, w]),
            Tensor::from_vec(depth, &[1, 1, h, w]),
        )
    }
}

/// Mean |a − b| over the pixels whose target `p + F(p)` lies at least one pixel inside the
/// image, and the fraction of such pixels.
fn visible_error(
    a: &Tensor<f64>,
    b: &Tensor<f64>,
    flow: &Tensor<f64>,
    h: usize,
    w: usize,
) -> (f64, f64) {
    let f = flow.data();
    let (mut sum, mut count) = (0.0, 0usize);
    for p in 0..h * w {
        let (x, y) = ((p % w) as f64 + f[p], (p / w) as f64 + f[h * w + p]);
        if x >= 1.0 && x <= w as f64 - 2.0 && y >= 1.0 && y <= h as f64 - 2.0 {
            for c in 0..3 {
                sum += (a.data()[c * h * w + p] - b.data()[c * h * w + p]).abs();
            }
            count += 1;
        }
    }
    (
        sum / (3 * count.max(1)) as f64,
        count as f64 / (h * w) as f64,
    )
}

#[test]
fn warping_by_rigid_flow_reproduces_the_target_view() {
    let (h, w) = (24, 32);
    let scene = PlaneScene {
        k: Intrinsics::new(22.0, 22.0, 15.5, 11.5),
        normal: Vector3::new(0.0, -0.35, 1.0).normalize(),
        d: 6.0,
        pose: [0.35, -0.1, 0.6, 0.01, 0.03, -0.02],
        h,
        w,
    };
    let (img_t, depth_t) = scene.render(false);
    let (img_s, depth_s) = scene.render(true);
    let k = scene.k.to_tensor::<f64>();
    let pose = Tensor::from_f64s(&scene.pose, &[1, 6]);

    // forward: Î_t(p) = I_{t+1}(p + F^rig_{t,t+1}(p)) ≈ I_t(p) where visible
    let fwd = rigid_flow(&depth_t, &pose, &k, false);
    let max_flow = fwd.data().iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(
        max_flow > 2.0,
        "the scene should move by several pixels ({max_flow})"
    );
    let warped = warp(&img_s, &fwd);
    let (err, vis) = visible_error(&warped, &img_t, &fwd, h, w);
    let (base, _) = visible_error(&img_s, &img_t, &fwd, h, w);
    assert!(vis > 0.5, "only {vis} of the pixels stay visible");
    // bilinear interpolation of a texture with ≥ 7 px periods: error ≲ 0.02 per channel
    assert!(
        err < 0.015 && err < base / 8.0,
        "warp error {err} (unwarped {base})"
    );

    // backward: Î_{t+1}(q) = I_t(q + F^rig_{t+1,t}(q)) with D_{t+1} and the inverse pose
    let bwd = rigid_flow(&depth_s, &pose, &k, true);
    let warped_b = warp(&img_t, &bwd);
    let (err_b, vis_b) = visible_error(&warped_b, &img_s, &bwd, h, w);
    let (base_b, _) = visible_error(&img_t, &img_s, &bwd, h, w);
    assert!(vis_b > 0.5);
    assert!(
        err_b < 0.015 && err_b < base_b / 8.0,
        "warp error {err_b} (unwarped {base_b})"
    );

    // the rigid flows of the two views are forward–backward consistent
    let m = validity_mask(&fwd, &bwd, &MaskConfig::default());
    let check = forward_backward_check(&fwd, &bwd, &MaskConfig::default());
    let inside: f64 = check.inside.data().iter().sum();
    let kept: f64 = m.data().iter().sum();
    assert!(
        kept >= 0.95 * inside,
        "kept {kept} of {inside} visible pixels"
    );
}

// ----- forward–backward mask -------------------------------------------------------------

fn constant_flow(n: usize, h: usize, w: usize, dx: f64, dy: f64) -> Tensor<f64> {
    let mut v = Vec::new();
    for _ in 0..n {
        v.extend(std::iter::repeat_n(dx, h * w));
        v.extend(std::iter::repeat_n(dy, h * w));
    }
    Tensor::from_vec(v, &[n, 2, h, w])
}

#[test]
fn mask_keeps_a_consistent_pair_and_rejects_an_inconsistent_one() {
    let (h, w) = (6, 8);
    let fwd = constant_flow(1, h, w, 1.5, 0.5).requires_grad();
    let cfg = MaskConfig::default();
    assert_eq!(
        cfg,
        MaskConfig {
            gamma1: 0.01,
            gamma2: 0.5,
            out_of_image: true
        }
    );

    // consistent: the backward flow undoes the forward one
    let good = constant_flow(1, h, w, -1.5, -0.5);
    let c = forward_backward_check(&fwd, &good, &cfg);
    let m = validity_mask(&fwd, &good, &cfg);
    assert!(!m.needs_grad(), "the mask is a constant");
    for v in 0..h {
        for u in 0..w {
            let inside = (u as f64 + 1.5) <= (w - 1) as f64 && (v as f64 + 0.5) <= (h - 1) as f64;
            let i = v * w + u;
            assert_eq!(c.inside.data()[i], if inside { 1.0 } else { 0.0 });
            // every tap of an inside target is inside, so b̂ = bwd exactly and lhs = 0
            assert_eq!(
                m.data()[i],
                if inside { 1.0 } else { 0.0 },
                "pixel ({u},{v})"
            );
        }
    }
    // out-of-image test off: the inside pixels are unchanged, some outside ones are kept
    let open = MaskConfig {
        out_of_image: false,
        ..cfg
    };
    let m2 = validity_mask(&fwd, &good, &open);
    assert!(m2.data().iter().zip(m.data()).all(|(a, b)| a >= b));

    // inconsistent: the backward flow goes the same way, |f + b̂|² = 10 > 0.01·5 + 0.5
    let bad = constant_flow(1, h, w, 1.5, 0.5);
    let m = validity_mask(&fwd, &bad, &cfg);
    assert!(m.data().iter().all(|&v| v == 0.0));
    // a small disagreement within γ2 is tolerated: |f + b̂|² = 0.45 ≤ 0.5 + 0.01·(…)
    let near = constant_flow(1, h, w, -1.5 + 0.6, -0.5 - 0.3);
    let m = validity_mask(&fwd, &near, &cfg);
    assert_eq!(
        m.data().iter().sum::<f64>(),
        c.inside.data().iter().sum::<f64>()
    );
}

#[test]
fn torch_fb_mask() {
    let c = fixture_case("fb_mask.json", "fb_mask");
    let p = &c["params"];
    let cfg = MaskConfig {
        gamma1: p["gamma1"].as_f64().unwrap(),
        gamma2: p["gamma2"].as_f64().unwrap(),
        out_of_image: true,
    };
    assert_eq!(cfg, MaskConfig::default());
    let fwd = t32(&c["inputs"]["fwd"]);
    let bwd = t32(&c["inputs"]["bwd"]);
    let r = forward_backward_check(&fwd, &bwd, &cfg);
    let o = &c["outputs"];
    assert_close(
        "bwd_warped",
        &r.bwd_warped.to_f64_vec(),
        &values(&o["bwd_warped"]),
        1e-5,
        1e-5,
    );
    assert_close("lhs", &r.lhs.to_f64_vec(), &values(&o["lhs"]), 1e-5, 1e-5);
    assert_close("rhs", &r.rhs.to_f64_vec(), &values(&o["rhs"]), 1e-5, 1e-5);
    assert_eq!(r.inside.to_f64_vec(), values(&o["inside"]));
    assert_eq!(r.mask.to_f64_vec(), values(&o["mask"]));
    let m = values(&o["mask"]);
    assert!(m.contains(&0.0) && m.contains(&1.0));
}

// ----- pyramids --------------------------------------------------------------------------

#[test]
fn pyramid_is_block_averaging() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let x = Tensor::<f64>::rand_uniform(&[2, 3, 16, 24], 0.0, 1.0, &mut rng);
    let p = pyramid(&x, 4);
    assert_eq!(p.len(), 4);
    assert_eq!(p[0].to_vec(), x.to_vec());
    for (s, level) in p.iter().enumerate() {
        let f = 1 << s;
        let (h, w) = (16 / f, 24 / f);
        assert_eq!(level.shape(), &[2, 3, h, w]);
        for nc in 0..6 {
            for v in 0..h {
                for u in 0..w {
                    let mut m = 0.0;
                    for dy in 0..f {
                        for dx in 0..f {
                            m += x.data()[nc * 384 + (v * f + dy) * 24 + u * f + dx];
                        }
                    }
                    m /= (f * f) as f64;
                    assert!((level.data()[(nc * h + v) * w + u] - m).abs() < 1e-12);
                }
            }
        }
    }
    // differentiable: the level-s gradient of a sum spreads 1/4^s over each block
    let xl = x.detach().requires_grad();
    pyramid(&xl, 3)[2].sum().backward();
    assert!(
        xl.grad()
            .unwrap()
            .data()
            .iter()
            .all(|&g| (g - 1.0 / 16.0).abs() < 1e-15)
    );

    let k0 = Intrinsics::new(40.0, 30.0, 11.5, 7.5);
    let ks = intrinsics_pyramid(&k_tensor::<f64>(&[k0]), 4);
    for (s, k) in ks.iter().enumerate() {
        assert_eq!(
            intrinsics_from_k(k)[0],
            k0.at_level(s, PrincipalPointRule::Proportional)
        );
    }
}
