//! Convolution and GEMM throughput on the ResNet-50 encoder shapes at 416×128, batch 4, f32.
//!
//! `cargo bench --bench conv` runs criterion (small samples; throughput in FLOP as
//! "elements", so criterion's `Gelem/s` reads as GFLOP/s) and then prints a table of best
//! times. FLOPs: `2·N·Cout·Cin·k²·Ho·Wo` per forward, 3× that for forward + backward
//! (input and weight gradients). Extra sections (slow; off by default):
//! - `CONV_BENCH_SWEEP=1`: forward time per shape for several column-buffer budgets;
//! - `CONV_BENCH_PASSES=1`: forward, input gradient and weight gradient separately;
//! - `CONV_BENCH_TILES=1`: one tile's im2col and GEMM on one thread, by budget (the tuning);
//! - `CONV_BENCH_BREAKDOWN=1`: im2col alone vs the GEMMs alone, per shape.
//!
//! `CONV_BENCH_REPS=n` sets the number of timed runs of the table (default 9).

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{Criterion, Throughput};
use resflow::tensor::gemm::{MatMut, MatRef, gemm};
use resflow::tensor::kernels::conv::{
    ConvGeom, ConvOptions, conv_backward_input, conv_backward_weight, conv_forward, im2col,
    im2col_cols,
};

struct Shape {
    name: &'static str,
    geom: ConvGeom,
}

fn shapes() -> Vec<Shape> {
    let g = |n, ci, co, h, w, k, s, p| {
        ConvGeom::new_2d(n, ci, co, [h, w], [k, k], [s, s], [p, p], [1, 1]).unwrap()
    };
    vec![
        Shape {
            name: "conv1 12→64 k7 s2 p3 @128×416",
            geom: g(4, 12, 64, 128, 416, 7, 2, 3),
        },
        Shape {
            name: "3×3 64→64 p1 @32×104",
            geom: g(4, 64, 64, 32, 104, 3, 1, 1),
        },
        Shape {
            name: "1×1 256→64 @32×104",
            geom: g(4, 256, 64, 32, 104, 1, 1, 0),
        },
        Shape {
            name: "3×3 256→256 p1 @8×26",
            geom: g(4, 256, 256, 8, 26, 3, 1, 1),
        },
    ]
}

struct Bufs {
    x: Vec<f32>,
    w: Vec<f32>,
    y: Vec<f32>,
    dx: Vec<f32>,
    dw: Vec<f32>,
}

fn bufs(g: &ConvGeom) -> Bufs {
    let f = |n: usize, s: u32| {
        (0..n)
            .map(|i| {
                ((i as u32).wrapping_mul(2654435761).wrapping_add(s) >> 8) as f32 / 16777216.0 - 0.5
            })
            .collect::<Vec<_>>()
    };
    Bufs {
        x: f(g.x_len(), 1),
        w: f(g.w_len(), 2),
        y: f(g.y_len(), 3),
        dx: vec![0.0; g.x_len()],
        dw: vec![0.0; g.w_len()],
    }
}

fn fwd(b: &mut Bufs, g: &ConvGeom, o: &ConvOptions) {
    conv_forward(&b.x, &b.w, None, &mut b.y, g, o);
}

fn fwd_bwd(b: &mut Bufs, g: &ConvGeom, o: &ConvOptions) {
    conv_forward(&b.x, &b.w, None, &mut b.y, g, o);
    // the cotangent: reuse y (same shape); the values do not change the cost
    conv_backward_input(&b.y, &b.w, &mut b.dx, g, false, o);
    conv_backward_weight(&b.x, &b.y, &mut b.dw, g, false, o);
}

/// Best (minimum) wall time in seconds of `reps` runs of `f` and of `g`, alternating
/// `g, f, g, f, …` after one warm-up of each.
fn best_interleaved(reps: usize, mut f: impl FnMut(), mut g: impl FnMut()) -> (f64, f64) {
    let time = |h: &mut dyn FnMut()| {
        let s = Instant::now();
        h();
        s.elapsed().as_secs_f64()
    };
    g();
    f();
    let (mut bf, mut bg) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..reps {
        bg = bg.min(time(&mut g));
        bf = bf.min(time(&mut f));
    }
    (bf, bg)
}

/// Best wall time in seconds of `reps` runs after one warm-up.
fn best(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn gemm_1024(a: &[f32], b: &[f32], c: &mut [f32]) {
    let n = 1024;
    gemm(
        MatMut::row_major(c, n, n),
        MatRef::row_major(a, n, n),
        MatRef::row_major(b, n, n),
        1.0,
        false,
        true,
    );
}

fn main() {
    let mut c = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
        .configure_from_args();
    let o = ConvOptions::default();
    let shapes = shapes();
    {
        let mut grp = c.benchmark_group("conv");
        for s in &shapes {
            let flops = 2 * s.geom.macs() as u64;
            let mut b = bufs(&s.geom);
            grp.throughput(Throughput::Elements(flops));
            grp.bench_function(format!("fwd {}", s.name), |bn| {
                bn.iter(|| fwd(black_box(&mut b), &s.geom, &o))
            });
            grp.throughput(Throughput::Elements(3 * flops));
            grp.bench_function(format!("fwd+bwd {}", s.name), |bn| {
                bn.iter(|| fwd_bwd(black_box(&mut b), &s.geom, &o))
            });
        }
        let n = 1024;
        let (a, bm) = (vec![0.5f32; n * n], vec![0.25f32; n * n]);
        let mut cm = vec![0.0f32; n * n];
        grp.throughput(Throughput::Elements(2 * (n * n * n) as u64));
        grp.bench_function("gemm 1024³ (2 threads)", |bn| {
            bn.iter(|| gemm_1024(&a, &bm, &mut cm))
        });
        grp.finish();
    }

    // ---- summary table: best of interleaved runs ----
    // The machine is shared: each conv run is paired with a 1024³ GEMM run right before it,
    // and the best (minimum) time of each is kept, so the conv / GEMM ratio compares runs
    // that saw about the same load.
    let n = 1024;
    let (a, bm) = (vec![0.5f32; n * n], vec![0.25f32; n * n]);
    let mut cm = vec![0.0f32; n * n];
    let gemm_flops = 2.0 * (n * n * n) as f64;
    let reps: usize = std::env::var("CONV_BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(9);
    println!(
        "\nthreads: {} (rayon), best of {reps} interleaved runs",
        rayon::current_num_threads()
    );
    println!(
        "| shape | fwd ms | fwd GFLOP/s | fwd / GEMM | fwd+bwd ms | fwd+bwd GFLOP/s | fwd+bwd / GEMM | GEMM 1024³ GFLOP/s (same runs) |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    let mut best_gemm = f64::INFINITY;
    for s in &shapes {
        let flops = 2.0 * s.geom.macs() as f64;
        let mut b = bufs(&s.geom);
        let (tf, tgf) = best_interleaved(
            reps,
            || fwd(&mut b, &s.geom, &o),
            || gemm_1024(&a, &bm, &mut cm),
        );
        let (tb, tgb) = best_interleaved(
            reps,
            || fwd_bwd(&mut b, &s.geom, &o),
            || gemm_1024(&a, &bm, &mut cm),
        );
        let tg = tgf.min(tgb);
        best_gemm = best_gemm.min(tg);
        let (rf, rb, rg) = (
            flops / tf / 1e9,
            3.0 * flops / tb / 1e9,
            gemm_flops / tg / 1e9,
        );
        println!(
            "| {} | {:.2} | {rf:.1} | {:.0}% | {:.2} | {rb:.1} | {:.0}% | {rg:.1} |",
            s.name,
            tf * 1e3,
            100.0 * rf / rg,
            tb * 1e3,
            100.0 * rb / rg
        );
    }
    println!(
        "gemm 1024³ f32 (parallel): best {:.2} ms, {:.1} GFLOP/s",
        best_gemm * 1e3,
        gemm_flops / best_gemm / 1e9
    );

    if std::env::var_os("CONV_BENCH_SWEEP").is_some() {
        println!("\nforward GFLOP/s by column-buffer budget (KiB):");
        let budgets = [64usize, 128, 256, 512, 1024, 2048, 4096, 8192];
        println!("| shape | {} |", budgets.map(|k| k.to_string()).join(" | "));
        for s in &shapes {
            let flops = 2.0 * s.geom.macs() as f64;
            let mut b = bufs(&s.geom);
            let row: Vec<String> = budgets
                .iter()
                .map(|&kib| {
                    let o = ConvOptions {
                        scratch_bytes: kib << 10,
                        ..ConvOptions::default()
                    };
                    let t = best(5, || fwd(&mut b, &s.geom, &o));
                    format!("{:.1}", flops / t / 1e9)
                })
                .collect();
            println!("| {} | {} |", s.name, row.join(" | "));
        }
    }

    if std::env::var_os("CONV_BENCH_PASSES").is_some() {
        println!(
            "\nper pass (best of {reps}, each interleaved with a 1024³ GEMM), GFLOP/s and % of that GEMM:"
        );
        for s in &shapes {
            let g = s.geom;
            let flops = 2.0 * g.macs() as f64;
            let mut b = bufs(&g);
            let (tf, g1) =
                best_interleaved(reps, || fwd(&mut b, &g, &o), || gemm_1024(&a, &bm, &mut cm));
            let Bufs { x, w, y, dx, dw } = &mut b;
            let (ti, g2) = best_interleaved(
                reps,
                || conv_backward_input(y, w, dx, &g, false, &o),
                || gemm_1024(&a, &bm, &mut cm),
            );
            let (tw, g3) = best_interleaved(
                reps,
                || conv_backward_weight(x, y, dw, &g, false, &o),
                || gemm_1024(&a, &bm, &mut cm),
            );
            let r = |t: f64, tg: f64| {
                format!(
                    "{:.1} ({:.0}%)",
                    flops / t / 1e9,
                    100.0 * (flops / t) / (gemm_flops / tg)
                )
            };
            println!(
                "{}: forward {}, input grad {}, weight grad {}",
                s.name,
                r(tf, g1),
                r(ti, g2),
                r(tw, g3)
            );
        }
    }

    if std::env::var_os("CONV_BENCH_TILES").is_some() {
        // One forward tile on one thread, im2col and GEMM timed apart, best of many short
        // runs (short runs are rarely preempted, so the best is close to an idle core).
        println!(
            "\none forward tile on one thread (best of 200): im2col µs + GEMM µs → GFLOP/s per core, by budget"
        );
        for s in &shapes {
            let g = s.geom;
            let b = bufs(&g);
            let (k, p) = (g.col_rows(), g.out_spatial());
            let xs = g.c_in * g.in_spatial();
            let mut line = format!("{}:", s.name);
            for kib in [64usize, 128, 256, 512, 1024, 2048, 4096] {
                let t = ((kib << 10) / (k * 4)).clamp(64, p);
                let p0 = (p / 2).min(p - t); // a tile from the middle of the image
                let mut col = vec![0.0f32; k * t];
                let mut y = vec![0.0f32; g.c_out * t];
                let t_col = if g.is_pointwise() {
                    0.0
                } else {
                    best(200, || im2col_cols(&b.x[..xs], &g, p0, p0 + t, &mut col))
                };
                let t_gemm = best(200, || {
                    gemm(
                        MatMut::row_major(&mut y, g.c_out, t),
                        MatRef::row_major(&b.w, g.c_out, k),
                        MatRef::row_major(&col, k, t),
                        1.0,
                        false,
                        false,
                    )
                });
                let rate = 2.0 * (g.c_out * k * t) as f64 / (t_col + t_gemm) / 1e9;
                line += &format!(
                    " {kib}K(T={t}): {:.0}+{:.0} µs {rate:.1};",
                    t_col * 1e6,
                    t_gemm * 1e6
                );
            }
            println!("{line}");
        }
        let n = 1024;
        let tg = best(10, || {
            gemm(
                MatMut::row_major(&mut cm, n, n),
                MatRef::row_major(&a, n, n),
                MatRef::row_major(&bm, n, n),
                1.0,
                false,
                false,
            )
        });
        println!(
            "gemm 1024³ on one thread: {:.1} GFLOP/s",
            gemm_flops / tg / 1e9
        );
    }

    if std::env::var_os("CONV_BENCH_BREAKDOWN").is_some() {
        println!(
            "\nbreakdown (whole-image im2col on 1 thread, and one whole-image GEMM per image, parallel):"
        );
        for s in &shapes {
            let g = s.geom;
            let b = bufs(&g);
            let (k, p) = (g.col_rows(), g.out_spatial());
            let mut col = vec![0.0f32; k * p];
            let xs = g.c_in * g.in_spatial();
            let t_col = best(3, || {
                for n in 0..g.batch {
                    im2col(&b.x[n * xs..(n + 1) * xs], &g, &mut col);
                }
            });
            let mut y = vec![0.0f32; g.c_out * p];
            let t_gemm = best(3, || {
                for _ in 0..g.batch {
                    gemm(
                        MatMut::row_major(&mut y, g.c_out, p),
                        MatRef::row_major(&b.w, g.c_out, k),
                        MatRef::row_major(&col, k, p),
                        1.0,
                        false,
                        true,
                    );
                }
            });
            println!(
                "{}: im2col {:.2} ms ({:.1} GB/s written), GEMM {:.2} ms ({:.1} GFLOP/s)",
                s.name,
                t_col * 1e3,
                (g.batch * k * p * 4) as f64 / t_col / 1e9,
                t_gemm * 1e3,
                2.0 * g.macs() as f64 / t_gemm / 1e9
            );
        }
    }
    c.final_summary();
}
