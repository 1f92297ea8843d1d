//! `verify`: run `golden.npz` through the artifact with tract and compare with the torch
//! outputs the export recorded. Checks (1) the full-window student against torch,
//! (2) the encoder, frame by frame, against torch's encoder-boundary output, and (3) the
//! streaming pair (encoder per frame + temporal) against the full-window student. An
//! `rgbd-sensor` artifact: (1) teacher.onnx against torch's teacher, (2) depth.onnx, frame by
//! frame, against the Python heatmaps of golden's sensor depth, exactly, and (3) rgbd.onnx
//! on rgb + depth against teacher.onnx on rgb + those heatmaps.

use std::collections::HashMap;
use std::path::Path;

use monolift_runtime::artifact::Artifact;
use monolift_runtime::backend::{self, BackendKind, BackendOptions};
use monolift_runtime::npz::read_npz;
use monolift_runtime::tensor::Tensor;
use serde::Serialize;

use crate::error::{Error, Result};

/// Tolerance of the split pair against the full-window model (same backend, same
/// weights; only the batching of the matrix products differs).
pub const SPLIT_TOLERANCE: f32 = 1e-5;

#[derive(Debug, Serialize)]
pub struct Check {
    pub what: String,
    pub max_abs_diff: f32,
    pub tolerance: f32,
    pub ok: bool,
}

#[derive(Debug, Serialize)]
pub struct VerifyReport {
    pub samples: usize,
    pub checks: Vec<Check>,
    pub ok: bool,
}

fn get<'a>(g: &'a std::collections::BTreeMap<String, Tensor>, name: &str, path: &Path) -> Result<&'a Tensor> {
    g.get(name).ok_or_else(|| Error::Verify(format!("{}: no array '{name}' in the golden file", path.display())))
}

fn check(checks: &mut Vec<Check>, what: String, a: &Tensor, b: &Tensor, tol: f32) -> Result<()> {
    let d = a
        .max_abs_diff(b)
        .ok_or_else(|| Error::Verify(format!("{what}: shapes {:?} and {:?} differ", a.shape, b.shape)))?;
    checks.push(Check { what, max_abs_diff: d, tolerance: tol, ok: d <= tol && d.is_finite() });
    Ok(())
}

pub fn verify(artifact_dir: &Path, golden_path: &Path, tolerance: f32) -> Result<VerifyReport> {
    let art = Artifact::load(artifact_dir)?;
    let m = &art.manifest;
    let golden = read_npz(golden_path)?;
    let rgb = get(&golden, &m.tensors.rgb, golden_path)?;
    let instr = get(&golden, &m.tensors.instruction, golden_path)?;
    let want_mean = get(&golden, &m.tensors.action_mean, golden_path)?;
    let want_std = get(&golden, &m.tensors.action_std, golden_path)?;
    let b = *rgb.shape.first().ok_or_else(|| Error::Verify("golden rgb is a scalar".into()))?;
    let h = m.history;
    let opts = BackendOptions::default();
    let mut checks = Vec::new();

    let syms: HashMap<String, usize> = [("batch".to_string(), b)].into();
    let mut full = backend::load(BackendKind::Tract, &art.path_of(&m.models.full), &m.models.full, &syms, &opts)?;
    if m.target == "rgbd-sensor" {
        checks.extend(verify_sensor(&art, &golden, golden_path, tolerance)?);
        let ok = checks.iter().all(|c| c.ok);
        return Ok(VerifyReport { samples: b, checks, ok });
    }
    if m.target == "rgbd" {
        // The golden teacher outputs were computed from random heatmaps, not from the
        // composed depth path: there is no torch reference here (the integration test
        // compares the composition with the Python pipeline). Check it runs and is finite.
        let out = full.run(vec![rgb.clone(), instr.clone()])?;
        let finite = out.iter().all(|t| t.as_f32().is_some_and(|v| v.iter().all(|x| x.is_finite())));
        let shapes_ok = out.len() == 2 && out[0].shape == want_mean.shape && out[1].shape == want_std.shape;
        checks.push(Check { what: "rgbd model runs under tract: finite, right shapes".into(), max_abs_diff: 0.0, tolerance, ok: finite && shapes_ok });
        // The streaming pair on sample 0: depth.onnx once per frame, teacher.onnx on the window.
        if let (Some(ds), Some(ts)) = (&m.models.depth, &m.models.teacher) {
            let mut depth = backend::load(BackendKind::Tract, &art.path_of(ds), ds, &[("batch".to_string(), 1)].into(), &opts)?;
            let mut teacher = backend::load(BackendKind::Tract, &art.path_of(ts), ts, &[("batch".to_string(), 1), ("frames".to_string(), h)].into(), &opts)?;
            let frame_len: usize = rgb.shape[2..].iter().product();
            let rgb_data = rgb.as_u8().ok_or_else(|| Error::Verify("golden rgb is not uint8".into()))?;
            let mut heat = Vec::with_capacity(h * frame_len);
            let mut shape = vec![1, 1];
            shape.extend_from_slice(&rgb.shape[2..]);
            for t in 0..h {
                let frame = Tensor::u8(shape.clone(), rgb_data[t * frame_len..(t + 1) * frame_len].to_vec());
                let hm = depth.run(vec![frame])?.remove(0);
                heat.extend_from_slice(hm.as_u8().ok_or_else(|| Error::Verify("depth.onnx did not return uint8".into()))?);
            }
            let mut wshape = vec![1, h];
            wshape.extend_from_slice(&rgb.shape[2..]);
            let inputs = backend::by_name(ts, vec![
                (m.tensors.rgb.as_str(), rgb.slice0(0, 1)),
                (crate::contract::DEPTH_HEATMAP, Tensor::u8(wshape, heat)),
                (m.tensors.instruction.as_str(), instr.slice0(0, 1)),
            ])?;
            let s = teacher.run(inputs)?;
            check(&mut checks, "rgbd streaming pair (depth per frame + teacher) vs rgbd window (mean)".into(), &s[0], &out[0].slice0(0, 1), SPLIT_TOLERANCE)?;
        }
        let ok = checks.iter().all(|c| c.ok);
        return Ok(VerifyReport { samples: b, checks, ok });
    }
    // (1) Full window, whole golden batch at once.
    let out = full.run(vec![rgb.clone(), instr.clone()])?;
    let (fm, fs) = (&out[0], &out[1]);
    check(&mut checks, format!("{} vs torch", m.tensors.action_mean), fm, want_mean, tolerance)?;
    check(&mut checks, format!("{} vs torch", m.tensors.action_std), fs, want_std, tolerance)?;

    // (2)+(3) Streaming pair, one sample and one frame at a time.
    if let (Some(enc_spec), Some(tmp_spec)) = (&m.models.encoder, &m.models.temporal) {
        let one: HashMap<String, usize> = [("batch".to_string(), 1), ("frames".to_string(), h)].into();
        let mut enc = backend::load(BackendKind::Tract, &art.path_of(enc_spec), enc_spec, &[("batch".to_string(), 1)].into(), &opts)?;
        let mut tmp = backend::load(BackendKind::Tract, &art.path_of(tmp_spec), tmp_spec, &one, &opts)?;
        let boundary = m.tensors.boundary.as_deref().and_then(|n| golden.get(n));
        let frame_len: usize = rgb.shape[2..].iter().product();
        let rgb_data = rgb.as_u8().ok_or_else(|| Error::Verify("golden rgb is not uint8".into()))?;
        let mut worst_enc = Vec::new();
        let (mut s_means, mut s_stds) = (Vec::new(), Vec::new());
        for s in 0..b {
            let mut tokens: Vec<Tensor> = Vec::with_capacity(h);
            for t in 0..h {
                let start = (s * h + t) * frame_len;
                let mut shape = vec![1, 1];
                shape.extend_from_slice(&rgb.shape[2..]);
                let frame = Tensor::u8(shape, rgb_data[start..start + frame_len].to_vec());
                let tok = enc.run(vec![frame])?.remove(0);
                if let Some(bd) = boundary {
                    worst_enc.push((tok.clone(), bd.slice0(s * h + t, 1)));
                }
                tokens.push(tok);
            }
            let mut shape = tokens[0].shape.clone();
            shape[0] = h;
            let data: Vec<f32> = tokens.iter().flat_map(|t| t.as_f32().unwrap().iter().copied()).collect();
            let out = tmp.run(vec![Tensor::f32(shape, data), instr.slice0(s, 1)])?;
            s_means.push(out[0].clone());
            s_stds.push(out[1].clone());
        }
        if !worst_enc.is_empty() {
            let d = worst_enc.iter().filter_map(|(a, b)| a.max_abs_diff(b)).fold(0.0f32, f32::max);
            checks.push(Check { what: "encoder per frame vs torch boundary".into(), max_abs_diff: d, tolerance, ok: d <= tolerance });
        }
        let cat = |v: &[Tensor]| {
            let mut shape = v[0].shape.clone();
            shape[0] = v.len();
            Tensor::f32(shape, v.iter().flat_map(|t| t.as_f32().unwrap().iter().copied()).collect())
        };
        check(&mut checks, "streaming pair vs full window (mean)".into(), &cat(&s_means), fm, SPLIT_TOLERANCE)?;
        check(&mut checks, "streaming pair vs full window (std)".into(), &cat(&s_stds), fs, SPLIT_TOLERANCE)?;
    }
    let ok = checks.iter().all(|c| c.ok);
    Ok(VerifyReport { samples: b, checks, ok })
}

/// The checks of an `rgbd-sensor` artifact (module docs).
fn verify_sensor(art: &Artifact, golden: &std::collections::BTreeMap<String, Tensor>, golden_path: &Path, tolerance: f32) -> Result<Vec<Check>> {
    use crate::contract as c;
    let m = &art.manifest;
    let (Some(ds), Some(ts), Some(depth_name)) = (&m.models.depth, &m.models.teacher, &m.tensors.depth) else {
        return Err(Error::Verify("an rgbd-sensor artifact needs depth.onnx, teacher.onnx and a depth tensor".into()));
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
    let run_teacher = |t: &mut Box<dyn backend::Backend>, hm: &Tensor| -> Result<Vec<Tensor>> {
        let inputs = backend::by_name(ts, vec![(m.tensors.rgb.as_str(), rgb.clone()), (c::DEPTH_HEATMAP, hm.clone()), (m.tensors.instruction.as_str(), instr.clone())])?;
        Ok(t.run(inputs)?)
    };
    // (1) the fused teacher against torch (golden's random heatmaps).
    let out = run_teacher(&mut teacher, heat)?;
    check(&mut checks, format!("{} vs torch", m.tensors.action_mean), &out[0], get(golden, &m.tensors.action_mean, golden_path)?, tolerance)?;
    check(&mut checks, format!("{} vs torch", m.tensors.action_std), &out[1], get(golden, &m.tensors.action_std, golden_path)?, tolerance)?;
    // (2) the heatmap ops, one frame per call, against depth.depth_to_heatmap: exactly.
    let mut depth = backend::load(BackendKind::Tract, &art.path_of(ds), ds, &[("batch".to_string(), 1)].into(), &opts)?;
    let frame_len: usize = sensor.shape[2..].iter().product();
    let sd = sensor.as_f32().ok_or_else(|| Error::Verify("golden depth is not float32".into()))?;
    let mut heat_frames = Vec::with_capacity(b * h * frame_len * 3);
    for f in 0..b * h {
        let mut shape = vec![1, 1];
        shape.extend_from_slice(&sensor.shape[2..]);
        let hm = depth.run(vec![Tensor::f32(shape, sd[f * frame_len..(f + 1) * frame_len].to_vec())])?.remove(0);
        heat_frames.extend_from_slice(hm.as_u8().ok_or_else(|| Error::Verify("depth.onnx did not return uint8".into()))?);
    }
    let got_heat = Tensor::u8(want_heat.shape.clone(), heat_frames);
    check(&mut checks, "depth.onnx per frame vs depth_to_heatmap (uint8 levels)".into(), &got_heat, want_heat, 0.0)?;
    // (3) the whole window from sensor depth against the teacher on the Python heatmaps.
    let mut full = backend::load(BackendKind::Tract, &art.path_of(&m.models.full), &m.models.full, &syms, &opts)?;
    let inputs = backend::by_name(&m.models.full, vec![(m.tensors.rgb.as_str(), rgb.clone()), (depth_name.as_str(), sensor.clone()), (m.tensors.instruction.as_str(), instr.clone())])?;
    let got = full.run(inputs)?;
    let want = run_teacher(&mut teacher, want_heat)?;
    check(&mut checks, "rgbd.onnx on sensor depth vs teacher on Python heatmaps (mean)".into(), &got[0], &want[0], SPLIT_TOLERANCE)?;
    Ok(checks)
}
