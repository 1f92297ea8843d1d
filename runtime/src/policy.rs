//! The policy: frames in, normalised Gaussian action parameters out, keeping the H-frame
//! window exactly as training built it.
//!
//! Window: before H frames exist the window repeats the episode's first frame
//! (`history_padding = "repeat-first"`, what `monolift_train.windows.Windows` does): after the
//! first frame f0 it is [f0, f0, f0], then [f0, f0, f1], [f0, f1, f2], ...
//!
//! Modes: `Streaming` runs `encoder.onnx` once on each new frame and keeps a ring of the
//! H latest encoder outputs for `temporal.onnx`; `Full` runs the full-window student on the
//! H latest frames. Both give the same actions (tested). For the RGB+Depth baseline
//! (`target = "rgbd"`) streaming runs `depth.onnx` (estimator + heatmap) once per new frame
//! and the fused `teacher.onnx` on the windows of frames and heatmaps; `Full` runs
//! `rgbd.onnx`, which estimates depth for all H frames every step. The RGB+Depth baseline
//! on sensor depth (`target = "rgbd-sensor"`) is the same with the frame's metric depth,
//! not its RGB, going into `depth.onnx` (heatmap ops only) and `rgbd.onnx`; its frames must
//! carry depth.

use std::collections::HashMap;
use std::collections::VecDeque;

use crate::backend::{self, Backend, BackendError, BackendKind, BackendOptions};
use crate::frame::Frame;
use crate::tensor::{DType, Tensor};
use monolift_artifact::manifest::{HistoryPadding, Manifest};
use monolift_artifact::Artifact;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// Once per new frame encoder.onnx (RGB+Depth: depth.onnx), then temporal.onnx
    /// (teacher.onnx) on the window.
    Streaming,
    /// student.onnx (RGB+Depth: rgbd.onnx) on the whole window every step.
    Full,
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Backend(#[from] BackendError),
    #[error("{0}")]
    Instruction(String),
    /// The artifact's precision has no graphs for the chosen backend.
    #[error("{0}")]
    Precision(String),
    #[error("frame is {got_w}x{got_h}, the policy takes {want_w}x{want_h}")]
    FrameSize {
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
    #[error("artifact has no streaming pair (encoder.onnx + temporal.onnx); use --mode full")]
    NoStreaming,
    #[error("this artifact (target rgbd-sensor) takes a depth image with every frame; feed frames with depth (stdin framing MLD1)")]
    NeedsDepth,
    #[error("the frame's depth image has {got} values, the artifact takes {want} (one per pixel)")]
    DepthSize { got: usize, want: usize },
    #[error("model output has {got} values, the manifest's action_dim is {want}")]
    ActionDim { got: usize, want: usize },
    #[error("{model}: output '{name}' is {got}, the action distribution must be float32")]
    OutputType { model: String, name: String, got: DType },
}

/// Normalised action distribution: the graph's mean and std.
#[derive(Clone, Debug, PartialEq)]
pub struct Gaussian {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// What runs each step.
enum Engine {
    /// `models.full` on the H latest frames. `sensor`: where rgb, depth and the instruction
    /// go among its inputs (rgbd-sensor only).
    Full {
        full: Box<dyn Backend>,
        sensor: Option<Vec<usize>>,
    },
    /// Student streaming pair: encoder per new frame, temporal on the ring of tokens.
    Student {
        encoder: Box<dyn Backend>,
        temporal: Box<dyn Backend>,
        token_shape: Vec<usize>,
    },
    /// RGB+Depth streaming pair: depth (estimator + heatmap) per new frame, the fused
    /// teacher on the rings of frames and heatmaps.
    /// `slots`: where rgb, the heatmap and the instruction go among the teacher's inputs.
    /// `sensor`: depth.onnx reads the frame's metric depth (rgbd-sensor), not its RGB.
    Rgbd {
        depth: Box<dyn Backend>,
        teacher: Box<dyn Backend>,
        slots: Vec<usize>,
        sensor: bool,
    },
}

pub struct Policy {
    manifest: Manifest,
    mode: Mode,
    engine: Engine,
    /// Where the manifest's `action_mean` and `action_std` sit among the outputs of the model
    /// that gives the action (full, temporal or teacher), and that model's file.
    action_slots: [usize; 2],
    action_model: String,
    frames: VecDeque<Vec<u8>>,
    tokens: VecDeque<Vec<f32>>,
    heatmaps: VecDeque<Vec<u8>>,
    depths: VecDeque<Vec<f32>>,
    instruction: Vec<f32>,
}

impl Policy {
    pub fn new(
        art: &Artifact,
        instruction: &str,
        kind: BackendKind,
        mode: Mode,
        opts: &BackendOptions,
    ) -> Result<Policy, PolicyError> {
        let m = art.manifest.clone();
        // the window below implements each padding the format has (one today); a new one
        // must be implemented here before this compiles
        match m.history_padding {
            HistoryPadding::RepeatFirst => {}
        }
        let instruction = art.instruction(instruction).map_err(PolicyError::Instruction)?.to_vec();
        let h = m.history;
        let window: HashMap<String, usize> = [("batch".to_string(), 1), ("frames".to_string(), h)].into();
        let frame: HashMap<String, usize> = [("batch".to_string(), 1), ("frames".to_string(), 1)].into();
        let sensor = m.tensors.depth.clone();
        // a low-precision artifact runs the graphs quantised for this backend, or nothing
        let models = m.models_for(kind.as_str()).map_err(PolicyError::Precision)?.clone();
        // a bf16 artifact: its float32 graphs with bf16 products in tract's kernels, or nothing
        let mut opts = opts.clone();
        if m.precision == monolift_artifact::Precision::Bf16 {
            backend::bf16_products().map_err(PolicyError::Precision)?;
            opts.bf16_products = true;
        }
        let opts = &opts;
        if let Some(w) = backend::precision_warning(kind, m.precision) {
            eprintln!("{w}");
        }
        let engine = match mode {
            Mode::Full => Engine::Full {
                full: backend::load(kind, &art.path_of(&models.full), &models.full, &window, opts)?,
                sensor: match &sensor {
                    Some(d) => Some(backend::input_slots(
                        &models.full,
                        &[&m.tensors.rgb, d, &m.tensors.instruction],
                    )?),
                    None => None,
                },
            },
            Mode::Streaming => match (&models.encoder, &models.temporal, &models.depth, &models.teacher) {
                (Some(es), Some(ts), _, _) => Engine::Student {
                    encoder: backend::load(kind, &art.path_of(es), es, &frame, opts)?,
                    temporal: backend::load(kind, &art.path_of(ts), ts, &window, opts)?,
                    token_shape: backend::concrete_shape(&ts.inputs[0].shape, &window)?,
                },
                (_, _, Some(ds), Some(ts)) => Engine::Rgbd {
                    depth: backend::load(kind, &art.path_of(ds), ds, &frame, opts)?,
                    teacher: backend::load(kind, &art.path_of(ts), ts, &window, opts)?,
                    slots: {
                        let t = &m.tensors;
                        let heat = t.depth_heatmap.as_deref().ok_or(PolicyError::NoStreaming)?;
                        backend::input_slots(ts, &[&t.rgb, heat, &t.instruction])?
                    },
                    sensor: sensor.is_some(),
                },
                _ => return Err(PolicyError::NoStreaming),
            },
        };
        let last = match (&engine, &models.temporal, &models.teacher) {
            (Engine::Full { .. }, _, _) => &models.full,
            (Engine::Student { .. }, Some(ts), _) | (Engine::Rgbd { .. }, _, Some(ts)) => ts,
            _ => return Err(PolicyError::NoStreaming),
        };
        let slots = backend::output_slots(last, &[&m.tensors.action_mean, &m.tensors.action_std])?;
        let (action_slots, action_model) = ([slots[0], slots[1]], last.file.clone());
        Ok(Policy {
            manifest: m,
            mode,
            engine,
            action_slots,
            action_model,
            frames: VecDeque::with_capacity(h),
            tokens: VecDeque::with_capacity(h),
            heatmaps: VecDeque::with_capacity(h),
            depths: VecDeque::with_capacity(h),
            instruction,
        })
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Act on another instruction of the artifact's table from the next step on (the window
    /// is kept; [`Policy::reset`] starts a new episode).
    pub fn set_instruction(&mut self, text: &str) -> Result<(), PolicyError> {
        let e = self.manifest.instruction(text).map_err(PolicyError::Instruction)?;
        self.instruction.clear();
        self.instruction.extend_from_slice(e);
        Ok(())
    }

    /// Forget the window: the next frame starts a new episode.
    pub fn reset(&mut self) {
        self.frames.clear();
        self.tokens.clear();
        self.heatmaps.clear();
        self.depths.clear();
    }

    fn push<T: Clone>(ring: &mut VecDeque<T>, item: T, h: usize) {
        if ring.is_empty() {
            for _ in 0..h {
                ring.push_back(item.clone());
            }
        } else {
            ring.pop_front();
            ring.push_back(item);
        }
    }

    /// One control step on the newest frame (already at the artifact's size).
    pub fn step(&mut self, frame: &Frame) -> Result<Gaussian, PolicyError> {
        let img = &self.manifest.image;
        if frame.width != img.width || frame.height != img.height {
            return Err(PolicyError::FrameSize {
                got_w: frame.width,
                got_h: frame.height,
                want_w: img.width,
                want_h: img.height,
            });
        }
        if self.manifest.tensors.depth.is_some() {
            match &frame.depth {
                None => return Err(PolicyError::NeedsDepth),
                Some(d) if d.len() != (img.width * img.height) as usize => {
                    return Err(PolicyError::DepthSize {
                        got: d.len(),
                        want: (img.width * img.height) as usize,
                    })
                }
                Some(_) => {}
            }
        }
        let h = self.manifest.history;
        let (fh, fw) = (img.height as usize, img.width as usize);
        let instr = Tensor::f32(vec![1, self.instruction.len()], self.instruction.clone());
        let window = |ring: &VecDeque<Vec<u8>>| {
            let mut data = Vec::with_capacity(h * fh * fw * 3);
            for f in ring {
                data.extend_from_slice(f);
            }
            Tensor::u8(vec![1, h, fh, fw, 3], data)
        };
        let out = match &mut self.engine {
            Engine::Full { full, sensor: None } => {
                Self::push(&mut self.frames, frame.rgb.clone(), h);
                full.run(vec![window(&self.frames), instr])?
            }
            Engine::Full {
                full,
                sensor: Some(slots),
            } => {
                Self::push(&mut self.frames, frame.rgb.clone(), h);
                Self::push(&mut self.depths, frame.depth.clone().expect("checked above"), h);
                let mut d = Vec::with_capacity(h * fh * fw);
                for f in &self.depths {
                    d.extend_from_slice(f);
                }
                full.run(backend::in_slots(
                    slots,
                    vec![window(&self.frames), Tensor::f32(vec![1, h, fh, fw], d), instr],
                ))?
            }
            Engine::Student {
                encoder,
                temporal,
                token_shape,
            } => {
                let x = Tensor::u8(vec![1, 1, fh, fw, 3], frame.rgb.clone());
                let tok = match encoder.run(vec![x])?.remove(0).data {
                    crate::tensor::TensorData::F32(v) => v,
                    _ => {
                        return Err(BackendError::Run {
                            backend: "encoder",
                            detail: "non-float output".into(),
                        }
                        .into())
                    }
                };
                Self::push(&mut self.tokens, tok, h);
                let mut data = Vec::with_capacity(token_shape.iter().product());
                for t in &self.tokens {
                    data.extend_from_slice(t);
                }
                temporal.run(vec![Tensor::f32(token_shape.clone(), data), instr])?
            }
            Engine::Rgbd {
                depth,
                teacher,
                slots,
                sensor,
            } => {
                let x = match (*sensor, &frame.depth) {
                    (true, Some(d)) => Tensor::f32(vec![1, 1, fh, fw], d.clone()),
                    _ => Tensor::u8(vec![1, 1, fh, fw, 3], frame.rgb.clone()),
                };
                let heat = match depth.run(vec![x])?.remove(0).data {
                    crate::tensor::TensorData::U8(v) if v.len() == frame.rgb.len() => v,
                    _ => {
                        return Err(BackendError::Run {
                            backend: "depth",
                            detail: "depth.onnx must return one uint8 heatmap frame".into(),
                        }
                        .into())
                    }
                };
                Self::push(&mut self.frames, frame.rgb.clone(), h);
                Self::push(&mut self.heatmaps, heat, h);
                teacher.run(backend::in_slots(
                    slots,
                    vec![window(&self.frames), window(&self.heatmaps), instr],
                ))?
            }
        };
        let read = |k: usize| {
            let (at, names) = (self.action_slots[k], &self.manifest.tensors);
            let name = if k == 0 { &names.action_mean } else { &names.action_std };
            match out.get(at).map(|t| (t.as_f32(), t.dtype())) {
                Some((Some(v), _)) => Ok(v.to_vec()),
                Some((None, got)) => Err(PolicyError::OutputType {
                    model: self.action_model.clone(),
                    name: name.clone(),
                    got,
                }),
                None => Err(PolicyError::Backend(BackendError::Run {
                    backend: "policy",
                    detail: format!(
                        "{}: {} outputs, '{name}' is number {}",
                        self.action_model,
                        out.len(),
                        at + 1
                    ),
                })),
            }
        };
        let (mean, std) = (read(0)?, read(1)?);
        let want = self.manifest.action.dim;
        if mean.len() != want || std.len() != want {
            return Err(PolicyError::ActionDim { got: mean.len(), want });
        }
        Ok(Gaussian { mean, std })
    }
}
