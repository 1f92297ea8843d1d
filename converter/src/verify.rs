//! `verify`: run `golden.npz` through the artifact with tract and compare with the torch
//! outputs the export recorded. The windows go through [`monolift_runtime::policy::Policy`],
//! the code the robot runs: per golden sample, a reset, the sample's instruction and its H
//! frames one step at a time, in both modes; only what the policy keeps inside (the encoder's
//! tokens, a depth model's heatmaps, the teacher on given heatmaps) is run on a backend
//! directly. Checks (1) the full-window student against torch, (2) the encoder, frame by
//! frame, against torch's encoder-boundary output (a tolerance relative to the tokens' scale
//! where that is over 1: [`scaled_tolerance`]), and (3) the streaming pair (encoder per
//! frame + temporal) against the full-window student. An `rgbd-sensor` artifact:
//! (1) teacher.onnx against torch's teacher, (2) depth.onnx, frame by frame, against the
//! Python heatmaps of golden's sensor depth, exactly, (3) rgbd.onnx on rgb + depth against
//! teacher.onnx on rgb + those heatmaps, and (4) the streaming pair against rgbd.onnx.

use std::collections::HashMap;
use std::path::Path;

use monolift_artifact::{Artifact, ModelSpec, Precision, QuantizationCheck, Target};
use monolift_runtime::backend::{self, BackendKind, BackendOptions};
use monolift_runtime::frame::Frame;
use monolift_runtime::policy::{Mode, Policy};
use monolift_runtime::tensor::Tensor;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::npz::read_npz;

/// Tolerance of the split pair against the full-window model (same backend, same
/// weights; only the batching of the matrix products differs).
pub const SPLIT_TOLERANCE: f32 = 1e-5;

#[derive(Debug, Serialize)]
pub struct Check {
    pub what: String,
    pub max_abs_diff: f32,
    /// A check gated on a quantile of per-window errors (a low-precision graph against the
    /// float32 one) rather than on `max_abs_diff`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub quantile: Option<QuantileGate>,
    pub tolerance: f32,
    pub ok: bool,
}

#[derive(Debug, Serialize)]
pub struct QuantileGate {
    /// e.g. 0.95: the 95th percentile (nearest rank) over the windows
    pub quantile: f32,
    pub abs_diff: f32,
}

#[derive(Debug, Serialize)]
pub struct VerifyReport {
    pub samples: usize,
    pub checks: Vec<Check>,
    pub ok: bool,
}

fn get<'a>(g: &'a std::collections::BTreeMap<String, Tensor>, name: &str, path: &Path) -> Result<&'a Tensor> {
    g.get(name)
        .ok_or_else(|| Error::Verify(format!("{}: no array '{name}' in the golden file", path.display())))
}

fn check(checks: &mut Vec<Check>, what: String, a: &Tensor, b: &Tensor, tol: f32) -> Result<()> {
    let d = a
        .max_abs_diff(b)
        .ok_or_else(|| Error::Verify(format!("{what}: shapes {:?} and {:?} differ", a.shape, b.shape)))?;
    checks.push(Check {
        what,
        max_abs_diff: d,
        quantile: None,
        tolerance: tol,
        ok: d <= tol && d.is_finite(),
    });
    Ok(())
}

/// The golden samples as a controller sees them: per sample its H frames (with the sensor's
/// depth where the artifact takes it), and a copy of the artifact whose instruction table
/// holds each sample's embedding under [`golden_name`].
struct Samples {
    art: Artifact,
    frames: Vec<Vec<Frame>>,
}

fn golden_name(s: usize) -> String {
    format!("golden sample {s}")
}

fn samples(art: &Artifact, rgb: &Tensor, instr: &Tensor, depth: Option<&Tensor>) -> Result<Samples> {
    let h = art.manifest.history;
    let &[b, t, fh, fw, 3] = rgb.shape.as_slice() else {
        return Err(Error::Verify(format!(
            "golden rgb is {:?}, not [batch, frames, height, width, 3]",
            rgb.shape
        )));
    };
    if t != h {
        return Err(Error::Verify(format!(
            "golden rgb has {t} frames per sample, the artifact's window is {h}"
        )));
    }
    let px = rgb
        .as_u8()
        .ok_or_else(|| Error::Verify("golden rgb is not uint8".into()))?;
    let emb = instr
        .as_f32()
        .ok_or_else(|| Error::Verify("golden instruction is not float32".into()))?;
    let dim = art.manifest.instruction_dim;
    if emb.len() != b * dim {
        return Err(Error::Verify(format!(
            "golden instruction has {} values, {b} samples of {dim} expected",
            emb.len()
        )));
    }
    let depth = match depth {
        Some(d) if d.shape.as_slice() == [b, h, fh, fw] => Some(
            d.as_f32()
                .ok_or_else(|| Error::Verify("golden depth is not float32".into()))?,
        ),
        Some(d) => {
            return Err(Error::Verify(format!(
                "golden depth is {:?}, not [{b}, {h}, {fh}, {fw}]",
                d.shape
            )))
        }
        None => None,
    };
    let (rgb_len, depth_len) = (fh * fw * 3, fh * fw);
    let mut art = art.clone();
    let mut frames = Vec::with_capacity(b);
    for s in 0..b {
        art.manifest
            .instructions
            .insert(golden_name(s), emb[s * dim..(s + 1) * dim].to_vec());
        frames.push(
            (s * h..(s + 1) * h)
                .map(|k| {
                    let f = Frame::new(fw as u32, fh as u32, px[k * rgb_len..(k + 1) * rgb_len].to_vec());
                    match depth {
                        Some(d) => f.with_depth(d[k * depth_len..(k + 1) * depth_len].to_vec()),
                        None => f,
                    }
                })
                .collect(),
        );
    }
    Ok(Samples { art, frames })
}

/// Every sample through one [`Policy`] in `mode`, on tract: reset, the sample's instruction,
/// its H frames; the last step's mean and std (the distribution the controller acts on),
/// stacked over the samples as `[batch, action_dim]`.
fn through_policy(sm: &Samples, mode: Mode) -> Result<(Tensor, Tensor)> {
    through_policy_on(sm, mode, BackendKind::Tract)
}

/// [`through_policy`] on the backend `kind`.
fn through_policy_on(sm: &Samples, mode: Mode, kind: BackendKind) -> Result<(Tensor, Tensor)> {
    let mut p = Policy::new(&sm.art, &golden_name(0), kind, mode, &BackendOptions::default())?;
    let (mut mean, mut std) = (Vec::new(), Vec::new());
    for (s, frames) in sm.frames.iter().enumerate() {
        p.reset();
        p.set_instruction(&golden_name(s))?;
        let mut last = None;
        for f in frames {
            last = Some(p.step(f)?);
        }
        let g = last.ok_or_else(|| Error::Verify("a window of no frames".into()))?;
        mean.extend(g.mean);
        std.extend(g.std);
    }
    let (b, a) = (sm.frames.len(), sm.art.manifest.action.dim);
    Ok((Tensor::f32(vec![b, a], mean), Tensor::f32(vec![b, a], std)))
}

/// The float32 graphs of `art` as an artifact of their own: what a low-precision artifact
/// was made from and is compared with (the artifact itself if it is float32).
pub fn float32_view(art: &Artifact) -> Artifact {
    let mut a = art.clone();
    a.manifest.precision = Precision::Fp32;
    a.manifest.quantization = None;
    a
}

/// The golden checks run on the float32 graphs; a low-precision artifact's own graphs are
/// checked against those by [`verify_quantized`].
pub fn verify(artifact_dir: &Path, golden_path: &Path, tolerance: f32) -> Result<VerifyReport> {
    let art = float32_view(&Artifact::load(artifact_dir)?);
    let m = &art.manifest;
    let golden = read_npz(golden_path)?;
    let rgb = get(&golden, &m.tensors.rgb, golden_path)?;
    let instr = get(&golden, &m.tensors.instruction, golden_path)?;
    let want_mean = get(&golden, &m.tensors.action_mean, golden_path)?;
    let want_std = get(&golden, &m.tensors.action_std, golden_path)?;
    let b = *rgb
        .shape
        .first()
        .ok_or_else(|| Error::Verify("golden rgb is a scalar".into()))?;
    let mut checks = Vec::new();
    if m.target == Target::RgbdSensor {
        checks.extend(verify_sensor(&art, &golden, golden_path, tolerance)?);
        let ok = checks.iter().all(|c| c.ok);
        return Ok(VerifyReport { samples: b, checks, ok });
    }
    let sm = samples(&art, rgb, instr, None)?;
    // (1) The full-window model, each sample's window as the policy builds it.
    let (fm, fs) = through_policy(&sm, Mode::Full)?;
    if m.target == Target::Rgbd {
        // The golden teacher outputs were computed from random heatmaps, not from the
        // composed depth path: there is no torch reference here (the integration test
        // compares the composition with the Python pipeline). Check it runs and is finite.
        let finite = [&fm, &fs]
            .iter()
            .all(|t| t.as_f32().is_some_and(|v| v.iter().all(|x| x.is_finite())));
        checks.push(Check {
            what: "rgbd model runs under tract: finite, right shapes".into(),
            max_abs_diff: 0.0,
            quantile: None,
            tolerance,
            ok: finite && fm.shape == want_mean.shape && fs.shape == want_std.shape,
        });
        // The streaming pair: depth.onnx once per frame, teacher.onnx on the window.
        if m.models.depth.is_some() && m.models.teacher.is_some() {
            let (sm_mean, _) = through_policy(&sm, Mode::Streaming)?;
            check(
                &mut checks,
                "rgbd streaming pair (depth per frame + teacher) vs rgbd window (mean)".into(),
                &sm_mean,
                &fm,
                SPLIT_TOLERANCE,
            )?;
        }
        let ok = checks.iter().all(|c| c.ok);
        return Ok(VerifyReport { samples: b, checks, ok });
    }
    check(
        &mut checks,
        format!("{} vs torch", m.tensors.action_mean),
        &fm,
        want_mean,
        tolerance,
    )?;
    check(
        &mut checks,
        format!("{} vs torch", m.tensors.action_std),
        &fs,
        want_std,
        tolerance,
    )?;
    if let Some(enc_spec) = &m.models.encoder {
        // (2) The encoder's tokens, which the policy keeps to itself: frame by frame on a
        // backend, against torch's boundary output.
        if let Some(bd) = m.tensors.boundary.as_deref().and_then(|n| golden.get(n)) {
            let mut enc = backend::load(
                BackendKind::Tract,
                &art.path_of(enc_spec),
                enc_spec,
                &[("batch".to_string(), 1)].into(),
                &BackendOptions::default(),
            )?;
            let mut d = 0.0f32;
            for (k, f) in sm.frames.iter().flatten().enumerate() {
                let x = Tensor::u8(vec![1, 1, f.height as usize, f.width as usize, 3], f.rgb.clone());
                let tok = enc.run(vec![x])?.remove(0);
                let diff = tok.max_abs_diff(&bd.slice0(k, 1)).ok_or_else(|| {
                    Error::Verify(format!(
                        "encoder tokens {:?} and torch's {:?} differ in shape",
                        tok.shape, bd.shape
                    ))
                })?;
                d = max_keeping_nan(d, diff);
            }
            let tol = scaled_tolerance(tolerance, bd);
            checks.push(Check {
                what: "encoder per frame vs torch boundary".into(),
                max_abs_diff: d,
                quantile: None,
                tolerance: tol,
                ok: d <= tol && d.is_finite(),
            });
        }
        // (3) The streaming pair (encoder per new frame, temporal on the ring of tokens).
        let (sm_mean, sm_std) = through_policy(&sm, Mode::Streaming)?;
        check(
            &mut checks,
            "streaming pair vs full window (mean)".into(),
            &sm_mean,
            &fm,
            SPLIT_TOLERANCE,
        )?;
        check(
            &mut checks,
            "streaming pair vs full window (std)".into(),
            &sm_std,
            &fs,
            SPLIT_TOLERANCE,
        )?;
    }
    let ok = checks.iter().all(|c| c.ok);
    Ok(VerifyReport { samples: b, checks, ok })
}

/// The checks of an `rgbd-sensor` artifact (module docs).
fn verify_sensor(
    art: &Artifact,
    golden: &std::collections::BTreeMap<String, Tensor>,
    golden_path: &Path,
    tolerance: f32,
) -> Result<Vec<Check>> {
    use crate::contract as c;
    let m = &art.manifest;
    let (Some(ds), Some(ts), Some(depth_name)) = (&m.models.depth, &m.models.teacher, &m.tensors.depth) else {
        return Err(Error::Verify(
            "an rgbd-sensor artifact needs depth.onnx, teacher.onnx and a depth tensor".into(),
        ));
    };
    let rgb = get(golden, &m.tensors.rgb, golden_path)?;
    let instr = get(golden, &m.tensors.instruction, golden_path)?;
    let heat = get(golden, c::DEPTH_HEATMAP, golden_path)?;
    let sensor = get(golden, depth_name, golden_path)?;
    let want_heat = get(golden, c::GOLDEN_SENSOR_HEATMAP, golden_path)?;
    let b = rgb.shape[0];
    let h = m.history;
    let opts = BackendOptions::default();
    let mut checks = Vec::new();
    let syms: HashMap<String, usize> = [("batch".to_string(), b), ("frames".to_string(), h)].into();
    let mut teacher = backend::load(BackendKind::Tract, &art.path_of(ts), ts, &syms, &opts)?;
    let [mean_at, std_at] = backend::output_slots(ts, &[&m.tensors.action_mean, &m.tensors.action_std])?[..] else {
        unreachable!("two names give two slots")
    };
    let run_teacher = |t: &mut Box<dyn backend::Backend>, hm: &Tensor| -> Result<Vec<Tensor>> {
        let inputs = backend::by_name(
            ts,
            vec![
                (m.tensors.rgb.as_str(), rgb.clone()),
                (c::DEPTH_HEATMAP, hm.clone()),
                (m.tensors.instruction.as_str(), instr.clone()),
            ],
        )?;
        Ok(t.run(inputs)?)
    };
    // (1) the fused teacher against torch (golden's random heatmaps).
    let out = run_teacher(&mut teacher, heat)?;
    check(
        &mut checks,
        format!("{} vs torch", m.tensors.action_mean),
        &out[mean_at],
        get(golden, &m.tensors.action_mean, golden_path)?,
        tolerance,
    )?;
    check(
        &mut checks,
        format!("{} vs torch", m.tensors.action_std),
        &out[std_at],
        get(golden, &m.tensors.action_std, golden_path)?,
        tolerance,
    )?;
    // (2) the heatmap ops, one frame per call, against depth.depth_to_heatmap: exactly.
    let mut depth = backend::load(
        BackendKind::Tract,
        &art.path_of(ds),
        ds,
        &[("batch".to_string(), 1)].into(),
        &opts,
    )?;
    let frame_len: usize = sensor.shape[2..].iter().product();
    let sd = sensor
        .as_f32()
        .ok_or_else(|| Error::Verify("golden depth is not float32".into()))?;
    let mut heat_frames = Vec::with_capacity(b * h * frame_len * 3);
    for f in 0..b * h {
        let mut shape = vec![1, 1];
        shape.extend_from_slice(&sensor.shape[2..]);
        let hm = depth
            .run(vec![Tensor::f32(
                shape,
                sd[f * frame_len..(f + 1) * frame_len].to_vec(),
            )])?
            .remove(0);
        heat_frames.extend_from_slice(
            hm.as_u8()
                .ok_or_else(|| Error::Verify("depth.onnx did not return uint8".into()))?,
        );
    }
    let got_heat = Tensor::u8(want_heat.shape.clone(), heat_frames);
    check(
        &mut checks,
        "depth.onnx per frame vs depth_to_heatmap (uint8 levels)".into(),
        &got_heat,
        want_heat,
        0.0,
    )?;
    // (3) the whole window from sensor depth, as the policy runs it, against the teacher on
    // the Python heatmaps; (4) the streaming pair (depth.onnx per frame + teacher) against it.
    let sm = samples(art, rgb, instr, Some(sensor))?;
    let (got, _) = through_policy(&sm, Mode::Full)?;
    let want = run_teacher(&mut teacher, want_heat)?;
    check(
        &mut checks,
        "rgbd.onnx on sensor depth vs teacher on Python heatmaps (mean)".into(),
        &got,
        &want[mean_at],
        SPLIT_TOLERANCE,
    )?;
    let (streamed, _) = through_policy(&sm, Mode::Streaming)?;
    check(
        &mut checks,
        "streaming pair (depth per frame + teacher) vs rgbd.onnx (mean)".into(),
        &streamed,
        &got,
        SPLIT_TOLERANCE,
    )?;
    Ok(checks)
}

/// How far two `[windows, action_dim]` outputs are apart in the controller's units (the
/// graph's x times the manifest's action std: for the mean and for the std alike).
struct ActionDiff {
    /// The largest |a - b| of any window and dimension (a NaN stays).
    max: f32,
    /// The mean |a - b| over windows and dimensions.
    mean: f32,
    /// Per window, the largest |a - b| over the action dimensions.
    per_window: Vec<f32>,
}

fn action_diff(a: &Tensor, b: &Tensor, action_std: &[f32]) -> Result<ActionDiff> {
    let (Some(x), Some(y)) = (a.as_f32(), b.as_f32()) else {
        return Err(Error::Verify("action outputs are not float32".into()));
    };
    let dim = action_std.len();
    if a.shape != b.shape || x.is_empty() || x.len() % dim != 0 {
        return Err(Error::Verify(format!(
            "action outputs {:?} and {:?} do not match the {}-d action",
            a.shape, b.shape, dim
        )));
    }
    let mut sum = 0.0f64;
    let mut per_window = Vec::with_capacity(x.len() / dim);
    for (p, q) in x.chunks(dim).zip(y.chunks(dim)) {
        let mut worst = 0.0f32;
        for (k, (u, v)) in p.iter().zip(q).enumerate() {
            let d = (u - v).abs() * action_std[k];
            worst = max_keeping_nan(worst, d);
            sum += d as f64;
        }
        per_window.push(worst);
    }
    let max = per_window.iter().copied().fold(0.0f32, max_keeping_nan);
    Ok(ActionDiff {
        max,
        mean: (sum / x.len() as f64) as f32,
        per_window,
    })
}

/// The tolerance of a check on unnormalised features (the encoder's tokens): `tolerance`
/// times the largest finite |value| of torch's `reference` where that is over 1, else
/// `tolerance` itself. An absolute bound must not fall under the float32 spacing of the
/// values it compares: a TriKD student of the hard study (seed 3, step 14,000) had tokens up
/// to 1,249, where one ulp is 1.2e-4, and tract's sums, ordered differently from torch's,
/// were 3.7e-4 (2.9e-7 relative) off; the actions, on the same weights, 1.9e-7.
fn scaled_tolerance(tolerance: f32, reference: &Tensor) -> f32 {
    let scale = reference
        .as_f32()
        .map(|v| v.iter().filter(|x| x.is_finite()).fold(1.0f32, |m, x| m.max(x.abs())))
        .unwrap_or(1.0);
    tolerance * scale
}

/// The larger of `m` and `d`, where a NaN on either side stays (`f32::max` would drop it).
fn max_keeping_nan(m: f32, d: f32) -> f32 {
    if m.is_nan() || d.is_nan() {
        f32::NAN
    } else {
        m.max(d)
    }
}

/// The `q` quantile of `values` by nearest rank: the ceil(q * n)-th smallest (q = 1: the
/// largest; at 64 values and q = 0.95, the 61st). A NaN counts as larger than any number,
/// so a quantile that reaches one is NaN (and never within a tolerance).
pub fn nearest_rank(values: &[f32], q: f32) -> f32 {
    if values.is_empty() {
        return f32::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or_else(|| a.is_nan().cmp(&b.is_nan())));
    let rank = ((q as f64 * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}

/// A low-precision artifact's graphs against its float32 graphs, per backend in `backends`,
/// on the windows of `windows` (an npz of rgb `[W, H, h, w, 3]` and instruction `[W, D]`
/// under the artifact's tensor names, e.g. the check windows `quantize` kept out of the
/// calibration): the streaming pair through the policy and the full-window graph once per
/// window, the action mean and std compared in the controller's units. Each result carries
/// the artifact's tolerance and, under a quantile gate (`gate_quantile`), that quantile of the
/// windows' errors (each window's largest over the action dimensions).
pub fn verify_quantized(art: &Artifact, windows: &Path, backends: &[BackendKind]) -> Result<Vec<QuantizationCheck>> {
    let m = &art.manifest;
    let q = m.quantization.as_ref().ok_or_else(|| {
        Error::Verify(format!(
            "{}: a float32 artifact has no low-precision graphs",
            art.dir.display()
        ))
    })?;
    let w = read_npz(windows)?;
    let (rgb, instr) = (
        get(&w, &m.tensors.rgb, windows)?,
        get(&w, &m.tensors.instruction, windows)?,
    );
    let sm = samples(art, rgb, instr, None)?;
    let reference = Samples {
        art: float32_view(&sm.art),
        frames: sm.frames.clone(),
    };
    let mut checks = Vec::new();
    // a bf16 artifact's graphs are the float32 ones, run with bf16 products
    let low_opts = BackendOptions {
        bf16_products: m.precision == monolift_artifact::Precision::Bf16,
        ..Default::default()
    };
    for &kind in backends {
        let low = m.models_for(kind.as_str()).map_err(Error::Verify)?;
        // The streaming pair through the policy, as the robot runs it; the full-window graph
        // once per window on the backend (the policy would run it at each of the H steps
        // that fill the window, and only the last one is compared).
        let pairs = [
            (
                "streaming",
                through_policy_on(&reference, Mode::Streaming, kind)?,
                through_policy_on(&sm, Mode::Streaming, kind)?,
            ),
            (
                "full window",
                full_window(art, &m.models.full, kind, rgb, instr, &BackendOptions::default())?,
                full_window(art, &low.full, kind, rgb, instr, &low_opts)?,
            ),
        ];
        for (label, (fm, fs), (qm, qs)) in pairs {
            for (output, a, b) in [("mean", &qm, &fm), ("std", &qs, &fs)] {
                let d = action_diff(a, b, &m.action.std)?;
                checks.push(QuantizationCheck {
                    backend: kind.as_str().into(),
                    output: format!("{label} {output}"),
                    max_abs_diff: d.max,
                    mean_abs_diff: d.mean,
                    quantile_abs_diff: q.gate_quantile.map(|g| nearest_rank(&d.per_window, g)),
                    tolerance: q.tolerance,
                });
            }
        }
    }
    Ok(checks)
}

/// `spec` (a full-window graph of `art`) on `kind`, once per window of `rgb` `[W, H, h, w, 3]`
/// with its instruction: the action mean and std stacked as `[W, action_dim]`.
fn full_window(
    art: &Artifact,
    spec: &ModelSpec,
    kind: BackendKind,
    rgb: &Tensor,
    instr: &Tensor,
    opts: &BackendOptions,
) -> Result<(Tensor, Tensor)> {
    let m = &art.manifest;
    let syms: HashMap<String, usize> = [("batch".to_string(), 1), ("frames".to_string(), m.history)].into();
    let mut model = backend::load(kind, &art.path_of(spec), spec, &syms, opts)?;
    let [mean_at, std_at] = backend::output_slots(spec, &[&m.tensors.action_mean, &m.tensors.action_std])?[..] else {
        unreachable!("two names give two slots")
    };
    let w = *rgb.shape.first().unwrap_or(&0);
    let (mut mean, mut std) = (Vec::new(), Vec::new());
    for k in 0..w {
        let inputs = backend::by_name(
            spec,
            vec![
                (m.tensors.rgb.as_str(), rgb.slice0(k, 1)),
                (m.tensors.instruction.as_str(), instr.slice0(k, 1)),
            ],
        )?;
        let out = model.run(inputs)?;
        let f = |t: &Tensor| {
            t.as_f32()
                .map(|v| v.to_vec())
                .ok_or_else(|| Error::Verify(format!("{}: the action is not float32", spec.file)))
        };
        mean.extend(f(&out[mean_at])?);
        std.extend(f(&out[std_at])?);
    }
    let a = m.action.dim;
    Ok((Tensor::f32(vec![w, a], mean), Tensor::f32(vec![w, a], std)))
}

/// A check within its tolerance (a NaN never is): its quantile (or, for a manifest of the
/// max gate, its max), and a NaN anywhere in the windows fails it whatever the quantile.
pub fn within(c: &QuantizationCheck) -> bool {
    let d = c.gated();
    d.is_finite() && d <= c.tolerance && !c.max_abs_diff.is_nan()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_nearest_rank_quantile_is_the_ceil_q_n_th_smallest() {
        let v: Vec<f32> = (1..=64).rev().map(|k| k as f32).collect(); // 64, 63, ..., 1
        assert_eq!(nearest_rank(&v, 0.95), 61.0); // ceil(60.8)
        assert_eq!(nearest_rank(&v, 1.0), 64.0);
        assert_eq!(nearest_rank(&v, 0.5), 32.0);
        assert_eq!(nearest_rank(&v[..16], 0.95), 64.0); // 16 windows: the 16th, the max
        assert_eq!(nearest_rank(&[3.0], 0.01), 3.0);
        assert!(nearest_rank(&[], 0.95).is_nan());
        // a NaN ranks above every number
        let with_nan = [1.0, f32::NAN, 2.0, 3.0];
        assert_eq!(nearest_rank(&with_nan, 0.75), 3.0);
        assert!(nearest_rank(&with_nan, 1.0).is_nan());
    }

    #[test]
    fn the_token_tolerance_scales_with_the_largest_token_over_one() {
        let tokens = |v: Vec<f32>| Tensor::f32(vec![1, v.len()], v);
        // O(1) tokens: the absolute tolerance as given
        assert_eq!(scaled_tolerance(1e-4, &tokens(vec![0.5, -0.9, 0.0])), 1e-4);
        // the hard study's TriKD seed 3: tokens up to 1,249 in magnitude
        let big = tokens(vec![3.0, -1249.0, 12.5]);
        let tol = scaled_tolerance(1e-4, &big);
        assert!((tol - 0.1249).abs() < 1e-6, "{tol}");
        let ulp = 1249.0f32.to_bits();
        let three_ulps = f32::from_bits(ulp + 3) - 1249.0; // 3.66e-4, the diff that failed
        assert!(three_ulps > 1e-4 && three_ulps <= tol);
        // non-finite values do not set the scale (a NaN diff fails the check by itself)
        assert_eq!(
            scaled_tolerance(1e-4, &tokens(vec![f32::INFINITY, f32::NAN, 2.0])),
            2e-4
        );
        // uint8 references (heatmaps) keep the absolute tolerance
        assert_eq!(scaled_tolerance(1e-4, &Tensor::u8(vec![1, 2], vec![255, 0])), 1e-4);
    }

    #[test]
    fn action_diff_is_in_controller_units_per_window() {
        // 3 windows of a 2-d action, std (2, 0.5)
        let a = Tensor::f32(vec![3, 2], vec![0.0, 0.0, 1.0, 1.0, 0.0, 4.0]);
        let b = Tensor::f32(vec![3, 2], vec![0.1, 0.0, 1.0, 1.2, 0.3, 0.0]);
        let d = action_diff(&a, &b, &[2.0, 0.5]).unwrap();
        let want = [0.2, 0.1, 2.0]; // max(0.1*2, 0), max(0, 0.2*0.5), max(0.3*2, 4*0.5)
        for (g, w) in d.per_window.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{:?}", d.per_window);
        }
        assert!((d.max - 2.0).abs() < 1e-6);
        // (0.2 + 0 + 0 + 0.1 + 0.6 + 2.0) / 6
        assert!((d.mean - 2.9 / 6.0).abs() < 1e-6, "{}", d.mean);
        let mut q = QuantizationCheck {
            backend: "tract".into(),
            output: "streaming mean".into(),
            max_abs_diff: d.max,
            mean_abs_diff: d.mean,
            quantile_abs_diff: Some(nearest_rank(&d.per_window, 0.6)), // the 2nd: 0.2
            tolerance: 0.5,
        };
        assert!(within(&q), "{q:?}");
        q.quantile_abs_diff = None; // the max gate: 2.0
        assert!(!within(&q));
        q.quantile_abs_diff = Some(0.2);
        q.max_abs_diff = f32::NAN;
        assert!(!within(&q));
    }
}
