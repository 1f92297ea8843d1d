//! Two policies stepped in alternation on the same frames, in one process: the per-step
//! latency of each and their ratio. Alternating step by step makes the comparison robust to
//! a machine whose speed drifts (a shared or throttled CPU): both sides see the same drift.
//!
//! ```text
//! cargo run --release -p monolift-runtime [--features ort] --example ab_step -- \
//!     ARTIFACT_A[:BACKEND] ARTIFACT_B[:BACKEND] [STEPS] [MODE] [THREADS | THREADS_A/THREADS_B]
//! ```
//! BACKEND is `tract` (default) or `ort` (needs `--features ort` and ORT_DYLIB_PATH); MODE
//! `streaming` (default) or `full`. Frames are seeded random RGB of the artifact's size
//! (each frame gets a depth image too, for rgbd-sensor artifacts); the first 10 steps of
//! each side are warm-up. Prints the median, p10 and p90 of each side and the ratio of the
//! medians B / A, and of the per-pair ratios' median.

use std::path::PathBuf;
use std::time::Instant;

use monolift_artifact::Artifact;
use monolift_runtime::backend::{BackendKind, BackendOptions};
use monolift_runtime::frame::Frame;
use monolift_runtime::policy::{Mode, Policy};

fn side(spec: &str, mode: Mode, threads: usize) -> anyhow::Result<(String, Policy)> {
    let (path, kind) = match spec.rsplit_once(':') {
        Some((p, "ort")) => (p, BackendKind::Ort),
        Some((p, "tract")) => (p, BackendKind::Tract),
        _ => (spec, BackendKind::Tract),
    };
    let art = Artifact::load(&PathBuf::from(path))?;
    let instr = art
        .manifest
        .instructions
        .keys()
        .next()
        .cloned()
        .ok_or_else(|| anyhow::anyhow!("{path}: no instruction table"))?;
    let policy = Policy::new(&art, &instr, kind, mode, &BackendOptions::with_threads(threads))?;
    Ok((format!("{path} [{kind:?}]"), policy))
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        anyhow::bail!(
            "usage: ab_step ARTIFACT_A[:BACKEND] ARTIFACT_B[:BACKEND] [STEPS] [MODE] [THREADS | THREADS_A/THREADS_B]"
        );
    }
    let steps: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(200);
    let mode = match args.get(3).map(String::as_str) {
        None | Some("streaming") => Mode::Streaming,
        Some("full") => Mode::Full,
        Some(m) => anyhow::bail!("mode {m:?}: streaming or full"),
    };
    // THREADS is one count for both sides, or A/B (e.g. 1/2) to compare thread counts.
    let threads = args.get(4).map(String::as_str).unwrap_or("1");
    let (ta_n, tb_n): (usize, usize) = match threads.split_once('/') {
        Some((x, y)) => (x.parse()?, y.parse()?),
        None => (threads.parse()?, threads.parse()?),
    };
    let (name_a, mut a) = side(&args[0], mode, ta_n)?;
    let (name_b, mut b) = side(&args[1], mode, tb_n)?;
    let (w, h) = (a.manifest().image.width, a.manifest().image.height);
    if (b.manifest().image.width, b.manifest().image.height) != (w, h) {
        anyhow::bail!("the two artifacts take frames of different sizes");
    }
    let mut seed = 0x2545f4914f6cdd1du64;
    let mut next = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    let warmup = 10;
    let frames: Vec<Frame> = (0..16)
        .map(|_| {
            let rgb = (0..w * h * 3).map(|_| next() as u8).collect();
            let depth = (0..w * h)
                .map(|_| 0.3 + (next() >> 40) as f32 / (1u64 << 24) as f32 * 2.0)
                .collect();
            Frame::new(w, h, rgb).with_depth(depth)
        })
        .collect();
    let (mut ta, mut tb, mut ratio) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..steps + warmup {
        let fr = &frames[i % frames.len()];
        // Alternate which side goes first, so neither always runs on a warmer cache.
        let time = |p: &mut Policy| -> anyhow::Result<f64> {
            let t0 = Instant::now();
            p.step(fr)?;
            Ok(t0.elapsed().as_secs_f64() * 1e3)
        };
        let (x, y) = if i % 2 == 0 {
            let x = time(&mut a)?;
            (x, time(&mut b)?)
        } else {
            let y = time(&mut b)?;
            (time(&mut a)?, y)
        };
        if i >= warmup {
            ta.push(x);
            tb.push(y);
            ratio.push(y / x);
        }
    }
    for v in [&mut ta, &mut tb, &mut ratio] {
        v.sort_by(f64::total_cmp);
    }
    println!("{steps} alternating steps ({mode:?}, {ta_n}/{tb_n} thread(s)), after {warmup} warm-up steps each");
    for (name, t) in [("A", &ta), ("B", &tb)] {
        let label = if name == "A" { &name_a } else { &name_b };
        println!(
            "{name} {label}: median {:.2} ms, p10 {:.2}, p90 {:.2}",
            quantile(t, 0.5),
            quantile(t, 0.1),
            quantile(t, 0.9)
        );
    }
    println!(
        "B / A: ratio of medians {:.3}, median of per-step ratios {:.3}",
        quantile(&tb, 0.5) / quantile(&ta, 0.5),
        quantile(&ratio, 0.5)
    );
    Ok(())
}
