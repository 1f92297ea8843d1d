//! The policy: frames in, normalised Gaussian action parameters out, keeping the H-frame
//! window exactly as training built it.
//!
//! Window: before H frames exist the window repeats the episode's first frame
//! (`history_padding = "repeat-first"`, what `monolift_train.data.Windows` does): after the
//! first frame f0 it is [f0, f0, f0], then [f0, f0, f1], [f0, f1, f2], ...
//!
//! Modes: `Streaming` runs `encoder.onnx` once on each new frame and keeps a ring of the
//! H latest encoder outputs for `temporal.onnx`; `Full` runs the full-window student on the
//! H latest frames. Both give the same actions (tested).

use std::collections::HashMap;
use std::collections::VecDeque;

use crate::artifact::Artifact;
use crate::backend::{self, Backend, BackendError, BackendKind, BackendOptions};
use crate::frame::Frame;
use crate::manifest::Manifest;
use crate::tensor::Tensor;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// encoder.onnx per new frame + temporal.onnx on the window of encoder outputs.
    Streaming,
    /// student.onnx on the whole window every step.
    Full,
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Backend(#[from] BackendError),
    #[error("{0}")]
    Instruction(String),
    #[error("frame is {got_w}x{got_h}, the policy takes {want_w}x{want_h}")]
    FrameSize { got_w: u32, got_h: u32, want_w: u32, want_h: u32 },
    #[error("artifact has no streaming pair (encoder.onnx + temporal.onnx); use --mode full")]
    NoStreaming,
    #[error("artifact history padding {0:?} is not supported (this runtime implements \"repeat-first\")")]
    Padding(String),
    #[error("model output has {got} values, the manifest's action_dim is {want}")]
    ActionDim { got: usize, want: usize },
}

/// Normalised action distribution: the graph's mean and std.
#[derive(Clone, Debug, PartialEq)]
pub struct Gaussian {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

pub struct Policy {
    manifest: Manifest,
    mode: Mode,
    full: Option<Box<dyn Backend>>,
    encoder: Option<Box<dyn Backend>>,
    temporal: Option<Box<dyn Backend>>,
    frames: VecDeque<Vec<u8>>,
    tokens: VecDeque<Vec<f32>>,
    token_shape: Vec<usize>,
    instruction: Vec<f32>,
}

impl Policy {
    pub fn new(art: &Artifact, instruction: &str, kind: BackendKind, mode: Mode, opts: &BackendOptions) -> Result<Policy, PolicyError> {
        let m = art.manifest.clone();
        if m.history_padding != "repeat-first" {
            return Err(PolicyError::Padding(m.history_padding.clone()));
        }
        let instruction = art.instruction(instruction).map_err(PolicyError::Instruction)?.to_vec();
        let h = m.history;
        let one: HashMap<String, usize> = [("batch".to_string(), 1), ("frames".to_string(), h)].into();
        let (mut full, mut encoder, mut temporal) = (None, None, None);
        let mut token_shape = Vec::new();
        match mode {
            Mode::Full => full = Some(backend::load(kind, &art.path_of(&m.models.full), &m.models.full, &one, opts)?),
            Mode::Streaming => {
                let (es, ts) = m.models.encoder.as_ref().zip(m.models.temporal.as_ref()).ok_or(PolicyError::NoStreaming)?;
                let enc_syms: HashMap<String, usize> = [("batch".to_string(), 1), ("frames".to_string(), 1)].into();
                encoder = Some(backend::load(kind, &art.path_of(es), es, &enc_syms, opts)?);
                temporal = Some(backend::load(kind, &art.path_of(ts), ts, &one, opts)?);
                token_shape = backend::concrete_shape(&ts.inputs[0].shape, &one)?;
            }
        }
        Ok(Policy {
            manifest: m,
            mode,
            full,
            encoder,
            temporal,
            frames: VecDeque::with_capacity(h),
            tokens: VecDeque::with_capacity(h),
            token_shape,
            instruction,
        })
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Forget the window: the next frame starts a new episode.
    pub fn reset(&mut self) {
        self.frames.clear();
        self.tokens.clear();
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
            return Err(PolicyError::FrameSize { got_w: frame.width, got_h: frame.height, want_w: img.width, want_h: img.height });
        }
        let h = self.manifest.history;
        let (fh, fw) = (img.height as usize, img.width as usize);
        let instr = Tensor::f32(vec![1, self.instruction.len()], self.instruction.clone());
        let out = match self.mode {
            Mode::Full => {
                Self::push(&mut self.frames, frame.rgb.clone(), h);
                let mut data = Vec::with_capacity(h * frame.rgb.len());
                for f in &self.frames {
                    data.extend_from_slice(f);
                }
                let x = Tensor::u8(vec![1, h, fh, fw, 3], data);
                self.full.as_mut().expect("full mode").run(vec![x, instr])?
            }
            Mode::Streaming => {
                let x = Tensor::u8(vec![1, 1, fh, fw, 3], frame.rgb.clone());
                let tok = self.encoder.as_mut().expect("streaming mode").run(vec![x])?.remove(0);
                let tok = match tok.data {
                    crate::tensor::TensorData::F32(v) => v,
                    _ => return Err(BackendError::Run { backend: "encoder", detail: "non-float output".into() }.into()),
                };
                Self::push(&mut self.tokens, tok, h);
                let mut data = Vec::with_capacity(self.token_shape.iter().product());
                for t in &self.tokens {
                    data.extend_from_slice(t);
                }
                let x = Tensor::f32(self.token_shape.clone(), data);
                self.temporal.as_mut().expect("streaming mode").run(vec![x, instr])?
            }
        };
        let (mean, std) = (out[0].as_f32().unwrap_or(&[]).to_vec(), out[1].as_f32().unwrap_or(&[]).to_vec());
        let want = self.manifest.action.dim;
        if mean.len() != want || std.len() != want {
            return Err(PolicyError::ActionDim { got: mean.len(), want });
        }
        Ok(Gaussian { mean, std })
    }
}
