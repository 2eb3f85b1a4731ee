//! The direct convolution kernel per instruction set against im2col + GEMM, on the shapes its
//! thresholds (`direct_conv::suits_for`, `suits_input_grad_for`) were chosen from: batch 4,
//! f32, the rayon pool (2 threads on the development VM), best of `DIRECT_BENCH_REPS`
//! (default 15) runs, the paths interleaved run by run (im2col, then each instruction set
//! the CPU has, Scalar left out) so that they see about the same load on a shared machine.
//!
//! `cargo bench --bench direct_conv` prints one row per shape (`DIRECT_BENCH_ONLY=a,b`: only
//! the shapes whose names contain `a` or `b`): milliseconds per path, a `*` where
//! `suits_for` / `suits_input_grad_for` takes the direct path for that instruction set.
//!
//! The im2col column runs faer's GEMM, which uses AVX-512 when the CPU has it: on such a CPU
//! it is not what an AVX2-only CPU would run next to the AVX2 kernel. (The AVX2 thresholds
//! were measured with faer's `avx512f` checks patched to `false` in a local copy, see
//! `suits_for`.)

use std::hint::black_box;
use std::time::Instant;

use resflow::tensor::kernels::conv::{ConvGeom, ConvOptions, conv_backward_input, conv_forward};
use resflow::tensor::kernels::direct_conv::{
    self, Isa, conv_forward_with, conv_input_grad_with, suits_for, suits_input_grad_for,
};

#[derive(Clone, Copy)]
enum Pass {
    Forward,
    /// The input gradient (strided: by stride phases; stride 1: the flipped-kernel forward).
    InputGrad,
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
    ]
}

fn data(n: usize, seed: u32) -> Vec<f32> {
    (0..n)
        .map(|i| {
            ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32 / 16777216.0 - 0.5
        })
        .collect()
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
    println!(
        "threads: {} (rayon), batch 4, best of {reps} interleaved runs, ms; * = the direct path \
         is taken for that instruction set",
        rayon::current_num_threads()
    );
    let names: Vec<&str> = isas.iter().map(|i| i.name()).collect();
    println!("| shape | im2col | {} |", names.join(" | "));
    println!("|---|---|{}", "---|".repeat(isas.len()));
    let im2col = ConvOptions {
        direct: false,
        ..ConvOptions::default()
    };
    let only = std::env::var("DIRECT_BENCH_ONLY").ok();
    for s in shapes() {
        if only
            .as_ref()
            .is_some_and(|o| !o.split(',').any(|p| s.name.contains(p.trim())))
        {
            continue;
        }
        let g = s.geom;
        let (x, w, dy) = (data(g.x_len(), 1), data(g.w_len(), 2), data(g.y_len(), 3));
        let (mut y, mut dx) = (vec![0.0f32; g.y_len()], vec![0.0f32; g.x_len()]);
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
            }
            black_box((&y, &dx));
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
        let cells: Vec<String> = isas
            .iter()
            .zip(&best[1..])
            .map(|(&isa, t)| {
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
                };
                format!("{:.2}{}", t * 1e3, if taken { " *" } else { "" })
            })
            .collect();
        println!(
            "| {} | {:.2} | {} |",
            s.name,
            best[0] * 1e3,
            cells.join(" | ")
        );
    }
}
