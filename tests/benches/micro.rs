//! Criterion micro-benchmarks on real artifacts: the runtime's per-step path (streaming and
//! full window, tract) and the compiler's strip of a joint export.
//!
//! `cargo bench -p monolift-integration --bench micro` after `bash scripts/quickstart.sh`
//! (or point MONOLIFT_BENCH_ARTIFACT / MONOLIFT_BENCH_JOINT at an artifact / joint.onnx).

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use monolift_artifact::Artifact;
use monolift_converter::{contract, passes::strip::strip, proto};
use monolift_integration::root;
use monolift_runtime::backend::{BackendKind, BackendOptions};
use monolift_runtime::frame::Frame;
use monolift_runtime::policy::{Mode, Policy};

fn path(var: &str, default: &str) -> PathBuf {
    std::env::var_os(var)
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join(default))
}

fn step(c: &mut Criterion) {
    let dir = path("MONOLIFT_BENCH_ARTIFACT", "out/quickstart/artifact");
    let art = Artifact::load(&dir)
        .unwrap_or_else(|e| panic!("{e}: run `bash scripts/quickstart.sh` or set MONOLIFT_BENCH_ARTIFACT"));
    let m = &art.manifest;
    let instr = m.instructions.keys().next().expect("an instruction table").clone();
    let (w, h) = (m.image.width, m.image.height);
    let frames: Vec<Frame> = (0..8u32)
        .map(|k| Frame::new(w, h, (0..w * h * 3).map(|i| ((i * 13 + k * 7) % 256) as u8).collect()))
        .collect();
    for mode in [Mode::Streaming, Mode::Full] {
        let mut p = Policy::new(&art, &instr, BackendKind::Tract, mode, &BackendOptions::default()).unwrap();
        let mut i = 0;
        c.bench_function(&format!("runtime step, tract, {mode:?}"), |b| {
            b.iter(|| {
                i += 1;
                p.step(&frames[i % frames.len()]).unwrap()
            })
        });
    }
}

fn compiler_strip(c: &mut Criterion) {
    let joint = path("MONOLIFT_BENCH_JOINT", "out/quickstart/joint.onnx");
    let model = proto::read_model(&joint, proto::DEFAULT_MAX_BYTES).unwrap_or_else(|e| panic!("{e}"));
    let outs = vec![
        contract::STUDENT_ACTION_MEAN.to_string(),
        contract::STUDENT_ACTION_STD.to_string(),
    ];
    c.bench_function("compiler strip (teacher out of the joint graph)", |b| {
        b.iter_batched(
            || model.clone(),
            |mut m| strip(&mut m, &outs).unwrap(),
            BatchSize::LargeInput,
        )
    });
}

criterion_group!(benches, step, compiler_strip);
criterion_main!(benches);
