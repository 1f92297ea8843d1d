//! monolift-run: flags -> settings -> library -> summary. Exit codes in `--help`.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use monolift_artifact::Artifact;
use monolift_runtime::action::{ActionMapper, SafeAction};
use monolift_runtime::backend::{BackendKind, BackendOptions};
use monolift_runtime::control::{self, LoopOptions, RunError};
use monolift_runtime::policy::{Mode, Policy, PolicyError};
use monolift_runtime::sink;
use monolift_runtime::source::{self, SourceError};

/// Every Rust allocation of the runtime goes through free lists: after the first step the
/// control loop's allocations (tract's per-node tensors among them) are recycled blocks,
/// not system allocations (`monolift_runtime::recycle`).
#[cfg(not(feature = "mimalloc"))]
#[global_allocator]
static ALLOCATOR: monolift_runtime::recycle::Recycling = monolift_runtime::recycle::Recycling;

/// The alternative (cargo feature `mimalloc`): no spin lock shared between threads, but
/// memory goes back to the system between steps (README, "Ours, glibc's or mimalloc?").
#[cfg(feature = "mimalloc")]
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

const AFTER_HELP: &str = "\
Backends: tract (default, pure Rust). ort needs a build with `--features ort` and the
onnxruntime library at run time: ORT_DYLIB_PATH=.venv/lib/python3.11/site-packages/
onnxruntime/capi/libonnxruntime.so.1.32.0 (the onnxruntime PyPI wheel ships it; built
against C API 24, so onnxruntime >= 1.24). Sources video:/camera: need `--features camera`.

stdin framing: per frame the ASCII magic MLF1, width and height as little-endian u32, then
width*height*3 bytes of RGB; frames must have the artifact's size. A frame with depth (an
rgbd-sensor artifact needs one with every frame) has the magic MLD1 and, after the RGB,
width*height little-endian float32 depths in metres.

Exit codes: 0 ok; 2 bad input (artifact refused: missing, tampered or mismatched file;
unknown instruction; bad source; empty image directory; unreadable image; wrong frame
size; a frame without depth for an rgbd-sensor artifact; bench: a baseline without a depth estimator, artifacts of different image size or H,
--iters 0); 3 inference failed; 4 the camera or video was lost (after --retries); 5 the
action sink (bench: its output files) failed. Whenever the run stops on an error, the safe action is sent first.";

/// MonoLift edge runtime: frames in, safe clamped actions out at the control rate.
#[derive(Parser)]
#[command(name = "monolift-run", version, after_help = AFTER_HELP)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the policy on a frame source and emit actions.
    Run(RunArgs),
    /// Table 2 on this machine: per-step time and parameters of the MonoLift student, the
    /// RGB+Depth baseline and (optionally) the RGB-only variant, on the same frames
    /// (built with the cargo feature `bench`; the controller's build leaves it out).
    #[cfg(feature = "bench")]
    Bench(BenchArgs),
    /// Print an artifact's manifest summary and its instructions (verifies the hashes).
    Info {
        #[arg(long)]
        artifact: PathBuf,
    },
}

/// How the policy runs: shared by `run` and `bench`.
#[derive(Args)]
struct EngineArgs {
    #[arg(long, value_enum, default_value_t = BackendKind::Tract)]
    backend: BackendKind,
    /// Intra-op threads for the backend (tract on AVX-512: our convolution/product kernels
    /// over a spinning pool; elsewhere tract's multithreaded matrix products); the models of
    /// a streaming policy share one pool of them.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// streaming: each new frame is encoded (for RGB+Depth: its depth estimated) once per
    /// step; full: every step recomputes the whole window.
    #[arg(long, value_enum, default_value_t = Mode::Streaming)]
    mode: Mode,
}

#[derive(Args)]
struct RunArgs {
    /// Artifact directory made by `monolift-compile package`.
    #[arg(long)]
    artifact: PathBuf,
    /// Run only artifacts signed by this key: a file with a hex ed25519 public key (from
    /// `monolift-compile keygen`) or a directory of `*.pub` files; repeatable. Without it,
    /// unsigned artifacts run too (a present signature must still verify).
    #[arg(long = "trusted-key", value_name = "PUB")]
    trusted_keys: Vec<PathBuf>,
    /// images:DIR | video:PATH | camera:INDEX | stdin
    #[arg(long)]
    source: String,
    /// Task instruction; must be one of the artifact's (see `monolift-run info`).
    #[arg(long)]
    instruction: String,
    #[command(flatten)]
    engine: EngineArgs,
    /// Sample from the Gaussian with this seed instead of taking its mean.
    #[arg(long)]
    sample: Option<u64>,
    /// stdout (JSON lines) | udp:HOST:PORT (one JSON datagram per action)
    #[arg(long, default_value = "stdout")]
    sink: String,
    /// Control rate in Hz (default: the manifest's); 0 runs as fast as frames come.
    #[arg(long)]
    rate: Option<f64>,
    /// What goes out instead of a non-finite action, or when the run stops on an error.
    #[arg(long, value_enum, default_value_t = SafeAction::Zero)]
    safe_action: SafeAction,
    /// Stop after this many steps.
    #[arg(long)]
    max_steps: Option<u64>,
    /// Retries of a failing camera before the safe action and exit code 4.
    #[arg(long, default_value_t = 5)]
    retries: u32,
    /// Keep freed blocks once the policy is loaded, so the loop's allocations (tract's
    /// per-node tensors) never reach the system allocator after the first step (same peak
    /// RSS here: 80 MB for the mt15 student either way). `false`: the system allocator
    /// throughout (for heap-debugging tools).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    recycle_heap: bool,
    /// Write the exit summary as JSON here too.
    #[arg(long)]
    summary_json: Option<PathBuf>,
}

#[cfg(feature = "bench")]
#[derive(Args)]
struct BenchArgs {
    /// The MonoLift student artifact (`monolift-compile package`).
    #[arg(long)]
    artifact: PathBuf,
    /// The RGB+Depth baseline artifact (`monolift-compile package --target rgbd`).
    #[arg(long)]
    baseline: PathBuf,
    /// The RGB-only variant's artifact (trained with loss.variant = "rgb-only").
    #[arg(long)]
    rgb_only: Option<PathBuf>,
    /// Timed steps per model.
    #[arg(long, default_value_t = 20)]
    iters: usize,
    /// Untimed steps first (the window fills, the backend settles).
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    #[command(flatten)]
    engine: EngineArgs,
    /// Seed of the synthetic frames.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where table2.json and table2.md go (`benches/table2_chart.py DIR` draws table2.png).
    #[arg(long, default_value = "bench")]
    out: PathBuf,
}

#[cfg(feature = "bench")]
fn bench(a: BenchArgs) -> ExitCode {
    use monolift_runtime::bench::{self, BenchError, BenchOptions, Inputs};
    let e = &a.engine;
    let o = BenchOptions {
        iters: a.iters,
        warmup: a.warmup,
        backend: e.backend,
        threads: e.threads,
        mode: e.mode,
        seed: a.seed,
    };
    let inp = Inputs {
        monolift: &a.artifact,
        baseline: &a.baseline,
        rgb_only: a.rgb_only.as_deref(),
    };
    let table = match bench::run(&inp, &o) {
        Ok(t) => t,
        Err(
            e @ BenchError::Policy {
                detail: PolicyError::Backend(_),
                ..
            },
        ) => return fail(exit::INFERENCE, e),
        Err(e) => return fail(exit::BAD_INPUT, e),
    };
    print!("{}", table.markdown());
    match table.write(&a.out) {
        Ok(files) => {
            for f in files {
                eprintln!("bench: wrote {}", f.display());
            }
            ExitCode::SUCCESS
        }
        Err(e) => fail(exit::SINK, e),
    }
}

mod exit {
    pub const BAD_INPUT: u8 = 2;
    pub const INFERENCE: u8 = 3;
    pub const SOURCE_LOST: u8 = 4;
    pub const SINK: u8 = 5;
}

fn fail(code: u8, msg: impl std::fmt::Display) -> ExitCode {
    eprintln!("error: {msg}");
    ExitCode::from(code)
}

fn run(a: RunArgs) -> ExitCode {
    let art = match Artifact::load(&a.artifact) {
        Ok(x) => x,
        Err(e) => return fail(exit::BAD_INPUT, e),
    };
    match monolift_artifact::signature::trusted_keys(&a.trusted_keys) {
        Ok(keys) => {
            if let Err(e) = art.require_trusted(&keys) {
                return fail(exit::BAD_INPUT, e);
            }
        }
        Err(e) => return fail(exit::BAD_INPUT, format!("--trusted-key: {e}")),
    }
    let opts = BackendOptions::with_threads(a.engine.threads.max(1));
    let mut policy = match Policy::new(&art, &a.instruction, a.engine.backend, a.engine.mode, &opts) {
        Ok(p) => p,
        Err(e @ PolicyError::Backend(_)) => return fail(exit::INFERENCE, e),
        Err(e) => return fail(exit::BAD_INPUT, e),
    };
    // Loaded: from here on freed blocks are recycled (the loop's allocations repeat).
    if a.recycle_heap {
        monolift_runtime::recycle::start();
    }
    let m = &art.manifest;
    let mut src = match source::open(&a.source, (m.image.width, m.image.height)) {
        Ok(s) => s,
        Err(e) => return fail(exit::BAD_INPUT, e),
    };
    let mut out = match sink::open(&a.sink) {
        Ok(s) => s,
        Err(e) => return fail(exit::BAD_INPUT, e),
    };
    let rate = a.rate.unwrap_or(m.control_rate_hz);
    let lo = LoopOptions {
        rate_hz: (rate > 0.0).then_some(rate),
        max_steps: a.max_steps,
        retries: a.retries,
        retry_delay: Duration::from_millis(100),
    };
    let mut mapper = ActionMapper::new(m.action.clone(), a.safe_action, a.sample);
    let (summary, result) = control::run(&mut policy, src.as_mut(), out.as_mut(), &mut mapper, &lo);
    eprintln!(
        "summary: {} steps, latency p50 {:.2} ms p99 {:.2} ms (max {:.2}), {} overruns at {} Hz, {} non-finite, {} safe actions, {} dropped frames [{:?} {:?}]",
        summary.steps, summary.p50_ms, summary.p99_ms, summary.max_ms, summary.overruns, rate, summary.nonfinite_events,
        summary.safe_actions, summary.dropped_frames, a.engine.backend, a.engine.mode
    );
    if let Some(p) = &a.summary_json {
        let _ = std::fs::write(p, serde_json::to_vec_pretty(&summary).unwrap_or_default());
    }
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let code = match &e {
                RunError::Source {
                    source: SourceError::Camera(_),
                    ..
                } => exit::SOURCE_LOST,
                RunError::Source { .. } => exit::BAD_INPUT,
                RunError::Policy {
                    source: PolicyError::NeedsDepth | PolicyError::DepthSize { .. },
                    ..
                } => exit::BAD_INPUT,
                RunError::Policy { .. } => exit::INFERENCE,
                RunError::Sink(_) => exit::SINK,
            };
            fail(code, e)
        }
    }
}

/// `info`'s precision lines: for an int8 or bf16 artifact, each backend's graph form (and an
/// int8 one's weight bits and calibration), and what `quantize` measured against the float32
/// graphs.
fn print_precision(m: &monolift_artifact::Manifest) {
    use monolift_artifact::GraphForm;
    let Some(q) = &m.quantization else {
        println!("precision: {}", m.precision);
        return;
    };
    let graphs: Vec<String> = q
        .backends()
        .iter()
        .map(|(name, g)| match g.form {
            GraphForm::Bf16Products => format!("{name} {} (the float32 graphs)", g.form.as_str()),
            _ => format!(
                "{name} {}, {}-bit weights, {} activations",
                g.form.as_str(),
                g.weight_bits,
                g.activations.as_str()
            ),
        })
        .collect();
    println!("precision: {} (graphs for {})", m.precision, graphs.join("; "));
    if let Some(c) = &q.calibration {
        println!(
            "calibration: {}{} on {} frames ({} windows) of {} (sha256 {}), seed {}",
            c.method,
            c.percentile.map(|p| format!(" {p}")).unwrap_or_default(),
            c.frames,
            c.windows,
            c.file,
            &c.sha256[..c.sha256.len().min(12)],
            c.seed
        );
    }
    let gate = q.gate_label();
    println!(
        "verified against fp32 (action units; the gate: {gate} of the check windows <= {}):",
        q.tolerance
    );
    for k in &q.checks {
        let gated = k
            .quantile_abs_diff
            .map(|d| format!("  {gate} {d:.4}"))
            .unwrap_or_default();
        println!(
            "  {:<6} {:<17} max {:.4}{gated}  mean {:.4}",
            k.backend, k.output, k.max_abs_diff, k.mean_abs_diff
        );
    }
}

fn main() -> ExitCode {
    match Cli::parse().cmd {
        Cmd::Run(a) => run(a),
        #[cfg(feature = "bench")]
        Cmd::Bench(a) => bench(a),
        Cmd::Info { artifact } => match Artifact::load(&artifact) {
            Ok(a) => {
                let m = &a.manifest;
                println!(
                    "artifact {} (format {}, target {}, variant {})",
                    artifact.display(),
                    m.format_version,
                    m.target,
                    m.provenance.variant
                );
                println!(
                    "image {}x{}, history {}, action dim {}, control {} Hz",
                    m.image.width, m.image.height, m.history, m.action.dim, m.control_rate_hz
                );
                println!(
                    "parameters: student {}{}",
                    m.models.full.parameters,
                    m.models
                        .encoder
                        .as_ref()
                        .map(|e| format!(", encoder {}", e.parameters))
                        .unwrap_or_default()
                );
                print_precision(m);
                if let Some(d) = &m.dataset {
                    println!(
                        "trained on: {} dataset {} ({}, {} fps), camera {}",
                        d.source, d.dataset, d.codebase_version, d.fps, d.camera_key
                    );
                }
                match &a.signer {
                    Some(k) => println!("signed: ed25519 key {k}"),
                    None => println!("signed: no"),
                }
                println!("instructions:");
                for k in m.instructions.keys() {
                    println!("  {k}");
                }
                ExitCode::SUCCESS
            }
            Err(e) => fail(exit::BAD_INPUT, e),
        },
    }
}
