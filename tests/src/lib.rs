//! Helpers for the cross-language integration tests: find the repository and the
//! project's Python, export a config to a temporary directory.

use std::path::{Path, PathBuf};
use std::process::Command;

pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The project's Python (`MONOLIFT_PYTHON_BIN`, else `.venv/bin/python`).
pub fn python() -> PathBuf {
    std::env::var_os("MONOLIFT_PYTHON_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join(".venv/bin/python"))
}

/// Run `python -m monolift_train ARGS`, panicking with its stderr on failure.
pub fn monolift_train(args: &[&str]) -> String {
    let out = Command::new(python())
        .arg("-m")
        .arg("monolift_train")
        .args(args)
        .current_dir(root())
        .output()
        .expect("python");
    assert!(
        out.status.success(),
        "monolift_train {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A tiny config (same architecture, small sizes) as TOML, for `variant`.
pub fn tiny_toml(dir: &Path, variant: &str) -> PathBuf {
    let p = dir.join(format!("tiny-{variant}.toml"));
    let text = format!(
        r#"name = "tiny"
[data]
path = "{data}"
synthetic = true
synthetic_episodes = 2
synthetic_steps = 8
[model]
image_size = 16
history = 3
stem_channels = 8
stage_channels = [8, 16]
stage_blocks = [1, 1]
norm_groups = 4
d_model = 32
decoder_layers = 2
decoder_heads = 2
ff_dim = 64
fusion_heads = 2
head_layers = 2
head_hidden = 32
[loss]
variant = "{variant}"
[train]
steps = 4
batch_size = 4
warmup_steps = 1
log_every = 1
checkpoint_every = 2
out_dir = "{run}"
device = "cpu"
"#,
        data = dir.join("tiny.hdf5").display(),
        run = dir.join("run").display()
    );
    std::fs::write(&p, text).unwrap();
    p
}

/// The tiny config of `variant` in `dir`: data, a few training steps, and the export of
/// the checkpoint into `dir` (joint.onnx, golden.npz). Returns the config's path.
pub fn trained_export(dir: &Path, variant: &str) -> PathBuf {
    let cfg = tiny_toml(dir, variant);
    monolift_train(&["data", "--config", cfg.to_str().unwrap()]);
    monolift_train(&["train", "--config", cfg.to_str().unwrap()]);
    export(&cfg, dir, Some(&dir.join("run/last.pt")));
    cfg
}

/// Export `config` (fresh weights, or a checkpoint) into `out`.
pub fn export(config: &Path, out: &Path, checkpoint: Option<&Path>) {
    let mut args = vec![
        "export",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    if let Some(c) = checkpoint {
        args.extend(["--checkpoint", c.to_str().unwrap()]);
    }
    monolift_train(&args);
}

/// Run a release binary of the workspace (`monolift-compile`, `monolift-run`) with null
/// stdin: (exit code, stdout, stderr).
pub fn run_release(bin: &str, args: &[&str]) -> (i32, String, String) {
    let exe = root().join("target/release").join(bin);
    let out = Command::new(&exe)
        .args(args)
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("{}: {e} (cargo build --release first)", exe.display()));
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `monolift-compile ARGS` (the release build): (exit code, stdout, stderr).
pub fn compile(args: &[&str]) -> (i32, String, String) {
    run_release("monolift-compile", args)
}

pub fn ort_compare(a: &Path, b: &Path, golden: &Path) -> serde_json::Value {
    let out = Command::new(python())
        .arg(root().join("tests/py/ort_compare.py"))
        .args([a, b, golden])
        .output()
        .expect("python");
    assert!(
        out.status.success(),
        "ort_compare failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The backends this build can test: tract, and ort when built with the feature and
/// `ORT_DYLIB_PATH` names the library.
pub fn backends() -> Vec<monolift_runtime::backend::BackendKind> {
    use monolift_runtime::backend::BackendKind;
    let mut v = vec![BackendKind::Tract];
    if cfg!(feature = "ort") && std::env::var_os("ORT_DYLIB_PATH").is_some() {
        v.push(BackendKind::Ort);
    }
    v
}
