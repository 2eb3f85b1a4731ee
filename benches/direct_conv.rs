//! The direct convolution kernels per instruction set against im2col + GEMM, on the shapes
//! their thresholds (`direct_conv::suits_for`, `suits_input_grad_for`,
//! `suits_weight_grad_for`) were chosen from: batch 4, f32, the rayon pool (2 threads on the
//! development VM), best of `DIRECT_BENCH_REPS` (default 15) runs, the paths interleaved run
//! by run (im2col, then each instruction set the CPU has, Scalar left out) so that they see
//! about the same load on a shared machine.
//!
//! `cargo bench --bench direct_conv` first runs criterion on the weight gradients (group
//! `weight_grad`, `direct <isa>` and `im2col` per shape; throughput in FLOP as "elements", so
//! criterion's `Gelem/s` reads as GFLOP/s; `DIRECT_BENCH_CRITERION=0` skips it), then prints
//! one row per shape (`DIRECT_BENCH_ONLY=a,b`: only the shapes whose names contain `a` or
//! `b`, for both parts): milliseconds per path, a `*` where `suits_for` /
//! `suits_input_grad_for` / `suits_weight_grad_for` takes the direct path for that
//! instruction set, and for the weight gradients GFLOP/s (`2·N·Cout·K·P`) after each time.
//!
//! The im2col column runs faer's GEMM, which uses AVX-512 when the CPU has it: on such a CPU
//! it is not what an AVX2-only CPU would run next to the AVX2 kernel. (The AVX2 thresholds
//! were measured with faer's `avx512f` checks patched to `false` in a local copy, see
//! `suits_for`.)

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{Criterion, Throughput};
use resflow::tensor::kernels::conv::{
    ConvGeom, ConvOptions, conv_backward_input, conv_backward_weight, conv_forward,
};
use resflow::tensor::kernels::direct_conv::{
    self, Isa, conv_forward_with, conv_input_grad_with, conv_weight_grad_with, suits_for,
    suits_input_grad_for, suits_weight_grad_for,
};

#[derive(Clone, Copy)]
enum Pass {
    Forward,
    /// The input gradient (strided: by stride phases; stride 1: the flipped-kernel forward).
    InputGrad,
    /// The weight gradient (direct: a reduction over output positions).
    WeightGrad,
}

struct Shape {
    name: &'static str,
    geom: ConvGeom,
    pass: Pass,
}

fn shapes() -> Vec<Shape> {
    let g2 = |ci, co, h, w, k, s, p| {
        ConvGeom::new_2d(4, ci, co, [h, w], [k, k], [s, s], [p, p], [1, 1]).unwrap()
    };
    let g3 = |ci, co, d, h, w| {
        ConvGeom::new(4, ci, co, [d, h, w], [3; 3], [1; 3], [1; 3], [1; 3]).unwrap()
    };
    let fwd = |name, geom| Shape {
        name,
        geom,
        pass: Pass::Forward,
    };
    let bwd = |name, geom| Shape {
        name,
        geom,
        pass: Pass::InputGrad,
    };
    let dw = |name, geom| Shape {
        name,
        geom,
        pass: Pass::WeightGrad,
    };
    let g2d = |ci, co, h, w, k, p, d| {
        ConvGeom::new_2d(4, ci, co, [h, w], [k, k], [1, 1], [p, p], [d, d]).unwrap()
    };
    vec![
        fwd("stem 12→64 k7 s2 @416×128", g2(12, 64, 128, 416, 7, 2, 3)),
        fwd("6→16 k7 s2 @416×128", g2(6, 16, 128, 416, 7, 2, 3)),
        fwd("16→32 k5 s2 @208×64", g2(16, 32, 64, 208, 5, 2, 2)),
        fwd("32→64 k3 s2 @104×32", g2(32, 64, 32, 104, 3, 2, 1)),
        fwd("3×3 64→64 @104×32", g2(64, 64, 32, 104, 3, 1, 1)),
        fwd("3×3 18→16 @416×128", g2(18, 16, 128, 416, 3, 1, 1)),
        fwd("3×3 32→32 @13×4", g2(32, 32, 4, 13, 3, 1, 1)),
        fwd("3×3 64→64 @26×8", g2(64, 64, 8, 26, 3, 1, 1)),
        fwd("3-D 64→32 @104×32×12", g3(64, 32, 12, 32, 104)),
        fwd("3-D 32→32 @52×16×6", g3(32, 32, 6, 16, 52)),
        fwd("3×3 128→128 @52×16", g2(128, 128, 16, 52, 3, 1, 1)),
        fwd("3×3 256→256 @26×8", g2(256, 256, 8, 26, 3, 1, 1)),
        bwd("dx 6→16 k7 s2 @416×128", g2(6, 16, 128, 416, 7, 2, 3)),
        bwd("dx 16→32 k5 s2 @208×64", g2(16, 32, 64, 208, 5, 2, 2)),
        bwd("dx 32→64 k3 s2 @104×32", g2(32, 64, 32, 104, 3, 2, 1)),
        bwd("dx 64→128 k3 s2 @52×16", g2(64, 128, 16, 52, 3, 2, 1)),
        bwd(
            "convT 3-D 32→16 k3 s2 @26×8×6",
            ConvGeom::transposed(
                4,
                32,
                16,
                [6, 8, 26],
                [3; 3],
                [2; 3],
                [1; 3],
                [1; 3],
                [1; 3],
            )
            .unwrap(),
        ),
        bwd(
            "dx 3×3 64→64 @104×32 (flipped)",
            g2(64, 64, 32, 104, 3, 1, 1),
        ),
        // weight gradients: the stereo refinement (StereoRefinement::Edge, 16 channels at full
        // resolution, dilations 1, 2, 4, 8), PoseNet's first three layers at both
        // resolutions, and around the bounds of `suits_weight_grad_for`
        dw(
            "dW refine 3×3 16→16 d1 @208×64",
            g2d(16, 16, 64, 208, 3, 1, 1),
        ),
        dw(
            "dW refine 3×3 16→16 d8 @208×64",
            g2d(16, 16, 64, 208, 3, 8, 8),
        ),
        dw(
            "dW refine 3×3 16→16 d1 @416×128",
            g2d(16, 16, 128, 416, 3, 1, 1),
        ),
        dw(
            "dW refine 3×3 16→16 d4 @416×128",
            g2d(16, 16, 128, 416, 3, 4, 4),
        ),
        dw(
            "dW refine conv0 3×3 7→16 @416×128",
            g2d(7, 16, 128, 416, 3, 1, 1),
        ),
        dw(
            "dW refine head 3×3 16→1 @416×128",
            g2d(16, 1, 128, 416, 3, 1, 1),
        ),
        dw("dW pose 6→16 k7 s2 @416×128", g2(6, 16, 128, 416, 7, 2, 3)),
        dw("dW pose 16→32 k5 s2 @208×64", g2(16, 32, 64, 208, 5, 2, 2)),
        dw("dW pose 32→64 k3 s2 @104×32", g2(32, 64, 32, 104, 3, 2, 1)),
        dw("dW pose 6→16 k7 s2 @208×64", g2(6, 16, 64, 208, 7, 2, 3)),
        dw("dW pose 16→32 k5 s2 @104×32", g2(16, 32, 32, 104, 5, 2, 2)),
        dw("dW 3×3 32→32 @104×32", g2(32, 32, 32, 104, 3, 1, 1)),
        dw("dW 3×3 64→64 @104×32", g2(64, 64, 32, 104, 3, 1, 1)),
        dw("dW 3×3 64→64 @52×16", g2(64, 64, 16, 52, 3, 1, 1)),
        dw("dW 3-D 32→32 @52×16×6", g3(32, 32, 6, 16, 52)),
    ]
}

fn data(n: usize, seed: u32) -> Vec<f32> {
    (0..n)
        .map(|i| {
            ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32 / 16777216.0 - 0.5
        })
        .collect()
}

/// Whether `name` passes `DIRECT_BENCH_ONLY`.
fn selected(name: &str, only: Option<&str>) -> bool {
    only.is_none_or(|o| o.split(',').any(|p| name.contains(p.trim())))
}

/// Criterion on the weight gradients: `im2col` and `direct <isa>` per shape, throughput in
/// FLOP (`2·N·Cout·K·P`).
fn criterion_weight_grads(isas: &[Isa], only: Option<&str>) {
    let mut c = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
        .configure_from_args();
    let im2col = ConvOptions {
        direct: false,
        ..ConvOptions::default()
    };
    let mut grp = c.benchmark_group("weight_grad");
    for s in shapes() {
        if !matches!(s.pass, Pass::WeightGrad) || !selected(s.name, only) {
            continue;
        }
        let g = s.geom;
        let (x, dy) = (data(g.x_len(), 1), data(g.y_len(), 3));
        let mut dw = vec![0.0f32; g.w_len()];
        grp.throughput(Throughput::Elements(2 * g.macs() as u64));
        grp.bench_function(format!("im2col {}", s.name), |b| {
            b.iter(|| conv_backward_weight(&x, &dy, black_box(&mut dw), &g, false, &im2col))
        });
        for &isa in isas {
            grp.bench_function(format!("direct {} {}", isa.name(), s.name), |b| {
                b.iter(|| conv_weight_grad_with(isa, &x, &dy, black_box(&mut dw), &g, false, true))
            });
        }
    }
    grp.finish();
}

fn main() {
    let reps: usize = std::env::var("DIRECT_BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(15);
    let isas: Vec<Isa> = direct_conv::supported_isas()
        .into_iter()
        .filter(|&i| i != Isa::Scalar)
        .collect();
    let only = std::env::var("DIRECT_BENCH_ONLY").ok();
    if std::env::var("DIRECT_BENCH_CRITERION").map_or(true, |v| v != "0") {
        criterion_weight_grads(&isas, only.as_deref());
    }
    println!(
        "threads: {} (rayon), batch 4, best of {reps} interleaved runs, ms (weight gradients: \
         ms / GFLOP/s); * = the direct path is taken for that instruction set",
        rayon::current_num_threads()
    );
    let names: Vec<&str> = isas.iter().map(|i| i.name()).collect();
    println!("| shape | im2col | {} |", names.join(" | "));
    println!("|---|---|{}", "---|".repeat(isas.len()));
    let im2col = ConvOptions {
        direct: false,
        ..ConvOptions::default()
    };
    for s in shapes() {
        if !selected(s.name, only.as_deref()) {
            continue;
        }
        let g = s.geom;
        let (x, w, dy) = (data(g.x_len(), 1), data(g.w_len(), 2), data(g.y_len(), 3));
        let (mut y, mut dx) = (vec![0.0f32; g.y_len()], vec![0.0f32; g.x_len()]);
        let mut dw = vec![0.0f32; g.w_len()];
        // run 0: im2col; run 1 + i: isas[i]
        let mut run = |path: usize| {
            let t = Instant::now();
            match (s.pass, path) {
                (Pass::Forward, 0) => conv_forward(&x, &w, None, &mut y, &g, &im2col),
                (Pass::Forward, i) => {
                    conv_forward_with(isas[i - 1], &x, &w, None, &mut y, &g, false, true)
                }
                (Pass::InputGrad, 0) => conv_backward_input(&dy, &w, &mut dx, &g, false, &im2col),
                (Pass::InputGrad, i) => {
                    conv_input_grad_with(isas[i - 1], &dy, &w, &mut dx, &g, false, true)
                }
                (Pass::WeightGrad, 0) => conv_backward_weight(&x, &dy, &mut dw, &g, false, &im2col),
                (Pass::WeightGrad, i) => {
                    conv_weight_grad_with(isas[i - 1], &x, &dy, &mut dw, &g, false, true)
                }
            }
            black_box((&y, &dx, &dw));
            t.elapsed().as_secs_f64()
        };
        let paths = 1 + isas.len();
        (0..paths).for_each(|p| {
            run(p);
        });
        let mut best = vec![f64::INFINITY; paths];
        for _ in 0..reps {
            for (p, b) in best.iter_mut().enumerate() {
                *b = b.min(run(p));
            }
        }
        let cell = |t: f64| match s.pass {
            Pass::WeightGrad => format!("{:.2} / {:.0}", t * 1e3, 2.0 * g.macs() as f64 / t / 1e9),
            _ => format!("{:.2}", t * 1e3),
        };
        let cells: Vec<String> = isas
            .iter()
            .zip(&best[1..])
            .map(|(&isa, &t)| {
                let taken = match s.pass {
                    Pass::Forward => suits_for(isa, &g),
                    Pass::InputGrad if g.stride == [1, 1, 1] => suits_for(
                        isa,
                        &ConvGeom {
                            c_in: g.c_out,
                            c_out: g.c_in,
                            ..g
                        },
                    ),
                    Pass::InputGrad => suits_input_grad_for(isa, &g),
                    Pass::WeightGrad => suits_weight_grad_for(isa, &g),
                };
                format!("{}{}", cell(t), if taken { " *" } else { "" })
            })
            .collect();
        println!("| {} | {} | {} |", s.name, cell(best[0]), cells.join(" | "));
    }
}
