//! Time the packed AVX-512 kernels on the student's shapes (encoder convolutions, temporal
//! projections): median ms and GFLOP/s of each on one thread, and on THREADS threads of the
//! spinning pool alternated run by run (`RAYON=1`: the convolutions' threads on tract's rayon
//! executor instead, the comparison README quotes).
//!
//! ```text
//! cargo run --release -p monolift-runtime --example conv_bench -- [RUNS] [THREADS]
//! ```

use std::time::Instant;

use monolift_runtime::ops::kernels::{supported, ConvGeometry, PackedConv};
use monolift_runtime::pool::share;

fn main() {
    let runs: usize = std::env::args().nth(1).map(|s| s.parse().expect("RUNS")).unwrap_or(50);
    let threads: usize = std::env::args()
        .nth(2)
        .map(|s| s.parse().expect("THREADS"))
        .unwrap_or(1);
    let exec = if threads > 1 {
        tract_linalg::multithread::Executor::multithread(threads)
    } else {
        Default::default()
    };
    if !supported() {
        eprintln!("no AVX-512F here");
        return;
    }
    // (name, c_in, hw, c_out, k, stride, pad): the mt15 student's ResNet-18 encoder at 128².
    let shapes = [
        ("stem 7x7/2", 3, 128, 64, 7, 2, 3),
        ("stage0 3x3", 64, 32, 64, 3, 1, 1),
        ("stage1 3x3/2", 64, 32, 128, 3, 2, 1),
        ("stage1 3x3", 128, 16, 128, 3, 1, 1),
        ("stage2 3x3/2", 128, 16, 256, 3, 2, 1),
        ("stage2 3x3", 256, 8, 256, 3, 1, 1),
        ("down 1x1/2", 128, 16, 256, 1, 2, 0),
    ];
    for (name, c_in, hw, c_out, k, s, p) in shapes {
        let geo = ConvGeometry::square(c_in, hw, c_out, k, s, p);
        let w: Vec<f32> = (0..c_out * geo.k())
            .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
            .collect();
        let x: Vec<f32> = (0..c_in * hw * hw)
            .map(|i| ((i * 104729) % 1000) as f32 / 1000.0 - 0.5)
            .collect();
        let conv = PackedConv::new(geo.clone(), &w, &[0.1; 0]).unwrap();
        let mut y = vec![0f32; c_out * geo.n()];
        let (mut pad, mut scratch) = (Vec::new(), Vec::new());
        let mut cols = vec![vec![0f32; conv.scratch_len()]; threads];
        // One thread and `threads` threads alternated run by run: both see the same drift.
        let mut t1 = Vec::with_capacity(runs);
        let mut tn = Vec::with_capacity(runs);
        for i in 0..runs + 3 {
            let t = Instant::now();
            conv.run(&x, &mut y, &mut pad, &mut scratch);
            let a = t.elapsed().as_secs_f64();
            let t = Instant::now();
            if threads > 1 {
                run_threads(&conv, &x, &mut y, &mut pad, &mut cols, threads, &exec);
            }
            let b = t.elapsed().as_secs_f64();
            if i >= 3 {
                t1.push(a);
                tn.push(b);
            }
        }
        let med = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let (m1, mn) = (med(&mut t1), med(&mut tn));
        let gf = |t: f64| 2.0 * geo.macs() as f64 / t / 1e9;
        print!(
            "{name:<14} m={c_out:<4} k={:<5} n={:<5} 1 thread {:7.3} ms {:6.1} GFLOP/s",
            geo.k(),
            geo.n(),
            m1 * 1e3,
            gf(m1)
        );
        if threads > 1 {
            print!(
                " | {threads} threads {:7.3} ms {:6.1} GFLOP/s ({:.2}x)",
                mn * 1e3,
                gf(mn),
                m1 / mn
            );
        }
        println!();
    }
    for shape in [(257, 256, 256), (9, 256, 256), (9, 256, 1024), (9, 1024, 256)] {
        bench_linear(runs, threads, shape);
    }
}

/// The temporal model's cross-attention K/V projection: 257 memory tokens × 256 → 256.
fn bench_linear(runs: usize, threads: usize, (m, k, n): (usize, usize, usize)) {
    use monolift_runtime::ops::kernels::PackedLinear;
    let w: Vec<f32> = (0..k * n).map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5).collect();
    let x: Vec<f32> = (0..m * k)
        .map(|i| ((i * 104729) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let lin = PackedLinear::new(m, k, n, &w).unwrap();
    let mut y = vec![0f32; m * n];
    let pool = monolift_runtime::pool::shared_pool(threads);
    let (mut t1, mut tn) = (Vec::new(), Vec::new());
    for i in 0..runs + 3 {
        let t = Instant::now();
        lin.run(&x, &mut y);
        let a = t.elapsed().as_secs_f64();
        let out = Out(y.as_mut_ptr());
        let out = &out;
        let t = Instant::now();
        pool.run(&|th| unsafe { lin.run_tiles(&x, share(lin.m_panels() * lin.n_panels(), th, threads), out.0) });
        let b = t.elapsed().as_secs_f64();
        if i >= 3 {
            t1.push(a);
            tn.push(b);
        }
    }
    t1.sort_by(f64::total_cmp);
    tn.sort_by(f64::total_cmp);
    let (m1, mn) = (t1[runs / 2], tn[runs / 2]);
    let gf = |t: f64| 2.0 * lin.macs() as f64 / t / 1e9;
    println!(
        "{:<14} m={m:<4} k={k:<5} n={n:<5} 1 thread {:7.3} ms {:6.1} GFLOP/s | {threads} threads {:7.3} ms {:6.1} GFLOP/s ({:.2}x)",
        "linear",
        m1 * 1e3,
        gf(m1),
        mn * 1e3,
        gf(mn),
        m1 / mn
    );
}

struct Out(*mut f32);
unsafe impl Send for Out {}
unsafe impl Sync for Out {}

fn run_threads(
    conv: &PackedConv,
    x: &[f32],
    y: &mut [f32],
    pad: &mut Vec<f32>,
    cols: &mut [Vec<f32>],
    threads: usize,
    exec: &tract_linalg::multithread::Executor,
) {
    pad.resize(conv.padded_len(), 0.0);
    conv.pad_input(x, pad);
    let out = Out(y.as_mut_ptr());
    let (pad, out) = (&*pad, &out);
    if std::env::var_os("RAYON").is_some() {
        tract_linalg::multithread::multithread_tract_scope(exec.clone(), || {
            tract_linalg::multithread::par_chunks_mut(cols, 1, conv.geo.macs(), |first, chunk| {
                for (i, c) in chunk.iter_mut().enumerate() {
                    unsafe { conv.run_panels(pad, share(conv.n_panels(), first + i, threads), c, out.0) };
                }
                Ok(())
            })
            .unwrap()
        });
    } else {
        let pool = monolift_runtime::pool::shared_pool(threads);
        let cols: Vec<std::sync::Mutex<&mut Vec<f32>>> = cols.iter_mut().map(std::sync::Mutex::new).collect();
        pool.run(&|t| {
            let mut c = cols[t].lock().unwrap();
            unsafe { conv.run_panels(pad, share(conv.n_panels(), t, threads), &mut c, out.0) };
        });
    }
}
