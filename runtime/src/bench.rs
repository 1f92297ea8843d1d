//! `monolift-run bench`: the paper's Table 2 (deployment efficiency) measured on this
//! machine. One process times the MonoLift student, the RGB+Depth baseline (depth
//! estimator, heatmap and fused teacher, RGB in) and optionally the RGB-only variant, on the same
//! frames, through the same `Policy::step` the control loop runs.
//!
//! Frames are synthetic (a seeded generator) at the artifacts' size; the same sequence
//! goes to every model. Per model: load, `warmup` steps (not timed: the window fills and
//! the backends settle), then `iters` timed steps; p50/p99 over those. It writes
//! `table2.json` and `table2.md`; `benches/table2_chart.py DIR` draws `table2.png` from the
//! JSON.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::backend::{BackendKind, BackendOptions};
use crate::frame::Frame;
use crate::policy::{Mode, Policy, PolicyError};
use monolift_artifact::{Artifact, ArtifactError, Target};

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Artifact(#[from] ArtifactError),
    #[error("{path}: {detail}")]
    Policy { path: PathBuf, detail: PolicyError },
    #[error("{0}")]
    Mismatch(String),
    #[error("--iters must be at least 1")]
    NoIters,
    #[error("{path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
}

#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub iters: usize,
    pub warmup: usize,
    pub backend: BackendKind,
    pub threads: usize,
    pub mode: Mode,
    pub seed: u64,
}

/// One row of Table 2.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub model: String,
    pub artifact: String,
    pub target: String,
    pub variant: String,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub mean_ms: f64,
    pub min_ms: f64,
    pub load_s: f64,
    /// Parameters of every graph the step runs (initializers + Constant tensors).
    pub parameters: u64,
    pub parameters_m: f64,
    /// p50 over MonoLift's p50.
    pub ratio: f64,
    pub note: String,
}

#[derive(Clone, Debug, Serialize)]
pub struct Table {
    pub rows: Vec<Row>,
    pub image: [u32; 2],
    pub history: usize,
    pub backend: String,
    pub threads: usize,
    pub mode: String,
    pub iters: usize,
    pub warmup: usize,
    pub frames: String,
    pub note: String,
}

/// The models to time: MonoLift, the RGB+Depth baseline, optionally RGB-only.
pub struct Inputs<'a> {
    pub monolift: &'a Path,
    pub baseline: &'a Path,
    pub rgb_only: Option<&'a Path>,
}

fn frames(n: usize, w: u32, h: u32, seed: u64) -> Vec<Frame> {
    // xorshift64*: deterministic, cheap, no dependency; smooth-ish content is irrelevant
    // to latency, so plain noise will do.
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            let rgb = (0..w as usize * h as usize * 3)
                .map(|_| {
                    s ^= s >> 12;
                    s ^= s << 25;
                    s ^= s >> 27;
                    (s.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 56) as u8
                })
                .collect();
            Frame::new(w, h, rgb)
        })
        .collect()
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn time_one(
    dir: &Path,
    art: &Artifact,
    frames: &[Frame],
    o: &BenchOptions,
    label: &str,
) -> Result<(Vec<f64>, f64), BenchError> {
    let perr = |detail| BenchError::Policy {
        path: dir.into(),
        detail,
    };
    let instruction = art.manifest.instructions.keys().next().cloned().unwrap_or_default();
    let t0 = Instant::now();
    let mut policy = Policy::new(
        art,
        &instruction,
        o.backend,
        o.mode,
        &BackendOptions::with_threads(o.threads.max(1)),
    )
    .map_err(perr)?;
    crate::recycle::start();
    let load_s = t0.elapsed().as_secs_f64();
    eprintln!(
        "bench: {label}: loaded in {load_s:.1} s; {} warm-up + {} timed steps",
        o.warmup, o.iters
    );
    let mut times = Vec::with_capacity(o.iters);
    let report_every = (o.iters / 5).max(1);
    for (i, f) in frames.iter().enumerate() {
        let t = Instant::now();
        let g = policy.step(f).map_err(perr)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        std::hint::black_box(g);
        if i >= o.warmup {
            times.push(ms);
            let k = times.len();
            if k % report_every == 0 || k == o.iters {
                eprintln!("bench: {label}: {k}/{} steps, last {ms:.1} ms", o.iters);
            }
        }
    }
    Ok((times, load_s))
}

/// Parameters of the graphs a step runs in `mode`.
fn step_parameters(art: &Artifact, mode: Mode) -> u64 {
    let m = &art.manifest.models;
    match (mode, &m.encoder, &m.temporal, &m.depth, &m.teacher) {
        (Mode::Streaming, Some(e), Some(t), _, _) => e.parameters + t.parameters,
        (Mode::Streaming, _, _, Some(d), Some(t)) => d.parameters + t.parameters,
        _ => m.full.parameters,
    }
}

/// Load and check the artifacts, time each, and build the table.
pub fn run(inp: &Inputs, o: &BenchOptions) -> Result<Table, BenchError> {
    if o.iters == 0 {
        return Err(BenchError::NoIters);
    }
    let mono = Artifact::load(inp.monolift)?;
    let base = Artifact::load(inp.baseline)?;
    let rgb = inp.rgb_only.map(Artifact::load).transpose()?;
    let mm = &mono.manifest;
    if mm.target != Target::Student {
        return Err(BenchError::Mismatch(format!(
            "{}: --artifact must be a MonoLift student artifact, this one's target is '{}'",
            inp.monolift.display(),
            mm.target
        )));
    }
    if base.manifest.target == Target::Rgbd && base.manifest.depth_estimator.is_none() {
        return Err(BenchError::Mismatch(format!(
            "{}: this rgbd artifact does not say which depth estimator it holds (packaged by an older monolift-compile); package it again",
            inp.baseline.display()
        )));
    }
    if base.manifest.target != Target::Rgbd {
        return Err(BenchError::Mismatch(format!(
            "{}: --baseline has no depth estimator (target '{}'); make the RGB+Depth baseline with \
             `monolift-compile package JOINT.onnx -o DIR --target rgbd --depth-model depth.onnx`",
            inp.baseline.display(),
            base.manifest.target
        )));
    }
    let mut others = vec![(inp.baseline, &base)];
    if let (Some(p), Some(a)) = (inp.rgb_only, rgb.as_ref()) {
        if a.manifest.target != Target::Student {
            return Err(BenchError::Mismatch(format!(
                "{}: --rgb-only must be a student artifact, its target is '{}'",
                p.display(),
                a.manifest.target
            )));
        }
        others.push((p, a));
    }
    for (p, a) in &others {
        let m = &a.manifest;
        if (m.image.height, m.image.width) != (mm.image.height, mm.image.width) || m.history != mm.history {
            return Err(BenchError::Mismatch(format!(
                "{} takes {}x{} frames with H = {}, {} takes {}x{} with H = {}: compare artifacts of one configuration",
                p.display(),
                m.image.height,
                m.image.width,
                m.history,
                inp.monolift.display(),
                mm.image.height,
                mm.image.width,
                mm.history
            )));
        }
    }
    let fr = frames(o.warmup + o.iters, mm.image.width, mm.image.height, o.seed);
    let est = base.manifest.depth_estimator.clone().expect("checked above");
    let variant = if est.variant.is_empty() {
        "from weights".to_string()
    } else {
        est.variant.clone()
    };
    let mut todo: Vec<(String, &Path, &Artifact, String)> = vec![
        ("MonoLift".into(), inp.monolift, &mono, format!("student of variant '{}' ({} training steps), RGB only", mm.provenance.variant, mm.provenance.train_step)),
        (
            format!("RGB+Depth (DA-V2 {variant})"),
            inp.baseline,
            &base,
            format!(
                "Depth Anything V2 {variant} at {s}x{s} ({p:.2}M parameters in the graph{a}; weights: {w}, latency does not depend on weight values) + heatmap ops + fused teacher of variant '{t}' ({n} training steps)",
                s = est.input_size,
                p = est.parameters as f64 / 1e6,
                a = est.architecture_parameters.map(|a| format!(", {:.2}M in the PyTorch model", a as f64 / 1e6)).unwrap_or_default(),
                w = est.weights,
                t = base.manifest.provenance.variant,
                n = base.manifest.provenance.train_step
            ),
        ),
    ];
    if let (Some(p), Some(a)) = (inp.rgb_only, rgb.as_ref()) {
        todo.push((
            "RGB-only".into(),
            p,
            a,
            format!(
                "same architecture, variant '{}' ({} training steps)",
                a.manifest.provenance.variant, a.manifest.provenance.train_step
            ),
        ));
    }
    // The cheap models first, back to back, then the baseline: after a large model the
    // caches and the allocator are in another state, which must not tilt the RGB-only row.
    let order: Vec<usize> = (0..todo.len()).filter(|&i| i != 1).chain([1]).collect();
    let mut timed = Vec::new();
    for &i in &order {
        let (label, dir, art, _) = &todo[i];
        timed.push((i, time_one(dir, art, &fr, o, label)?));
    }
    timed.sort_by_key(|(i, _)| *i);
    let mut rows = Vec::new();
    for ((label, dir, art, note), (_, (mut t, load_s))) in todo.into_iter().zip(timed) {
        t.sort_by(|a, b| a.total_cmp(b));
        let parameters = step_parameters(art, o.mode);
        rows.push(Row {
            model: label,
            artifact: dir.display().to_string(),
            target: art.manifest.target.to_string(),
            variant: art.manifest.provenance.variant.clone(),
            p50_ms: percentile(&t, 0.5),
            p99_ms: percentile(&t, 0.99),
            mean_ms: t.iter().sum::<f64>() / t.len() as f64,
            min_ms: t[0],
            load_s,
            parameters,
            parameters_m: parameters as f64 / 1e6,
            ratio: 0.0,
            note,
        });
    }
    let p0 = rows[0].p50_ms;
    for r in &mut rows {
        r.ratio = r.p50_ms / p0;
    }
    let mode_note = match o.mode {
        Mode::Streaming => "streaming: each step encodes (and, for RGB+Depth, estimates depth for) the new frame once",
        Mode::Full => "full window: each step recomputes all H frames (RGB+Depth estimates depth H times)",
    };
    Ok(Table {
        rows,
        image: [mm.image.height, mm.image.width],
        history: mm.history,
        backend: format!("{:?}", o.backend).to_lowercase(),
        threads: o.threads.max(1),
        mode: format!("{:?}", o.mode).to_lowercase(),
        iters: o.iters,
        warmup: o.warmup,
        frames: format!(
            "{} synthetic {}x{} RGB frames (seed {}), the same for every model",
            fr.len(),
            mm.image.width,
            mm.image.height,
            o.seed
        ),
        note: mode_note.into(),
    })
}

impl Table {
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "Per-step time, {} backend, {} thread(s), {} mode, {}x{} frames, H = {}; {} timed steps after {} warm-up.\n\n",
            self.backend, self.threads, self.mode, self.image[0], self.image[1], self.history, self.iters, self.warmup
        );
        s += "| model | time p50 (ms) | time p99 (ms) | params (M) | × MonoLift |\n| --- | ---: | ---: | ---: | ---: |\n";
        // Three significant figures or so, from sub-millisecond students to seconds.
        let ms = |v: f64| if v < 10.0 { format!("{v:.2}") } else { format!("{v:.1}") };
        let mparams = |v: f64| if v < 1.0 { format!("{v:.3}") } else { format!("{v:.1}") };
        for r in &self.rows {
            s += &format!(
                "| {} | {} | {} | {} | {:.2}× |\n",
                r.model,
                ms(r.p50_ms),
                ms(r.p99_ms),
                mparams(r.parameters_m),
                r.ratio
            );
        }
        s += &format!("\n{}.\n", self.note);
        for r in &self.rows {
            s += &format!("- {}: {} ({})\n", r.model, r.note, r.artifact);
        }
        s
    }

    /// Write table2.json and table2.md into `dir`.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>, BenchError> {
        let werr = |path: &Path| {
            let path = path.to_path_buf();
            move |source| BenchError::Write { path, source }
        };
        std::fs::create_dir_all(dir).map_err(werr(dir))?;
        let (j, m) = (dir.join("table2.json"), dir.join("table2.md"));
        std::fs::write(&j, serde_json::to_vec_pretty(self).expect("serialisable")).map_err(werr(&j))?;
        std::fs::write(&m, self.markdown()).map_err(werr(&m))?;
        Ok(vec![j, m])
    }
}
