//! onnxruntime backend through the `ort` crate, loaded at run time (`load-dynamic`): no
//! binary is downloaded at build time. The library comes from `ORT_DYLIB_PATH`, e.g. the
//! one the `onnxruntime` PyPI wheel ships:
//! `.venv/lib/python3.11/site-packages/onnxruntime/capi/libonnxruntime.so.1.32.0`.
//! Built against C API 24 (`api-24`): works with onnxruntime 1.24 or newer.

use std::collections::HashMap;
use std::path::Path;
use std::sync::OnceLock;

use ort::environment::{Environment, GlobalThreadPoolOptions};
use ort::session::Session;
use ort::value::{DynValue, Tensor as OrtTensor};

use super::{concrete_shape, Backend, BackendError, BackendOptions};
use crate::tensor::{Tensor, TensorData};
use monolift_artifact::manifest::ModelSpec;

pub struct OrtBackend {
    session: Session,
    shapes: Vec<Vec<usize>>,
    input_names: Vec<String>,
}

/// One onnxruntime environment per process, created on first use and kept alive, with
/// one intra-op thread pool that every session of that thread count shares. A streaming
/// policy runs two sessions (encoder, temporal) one after the other; with a pool each,
/// the idle pool's spinning threads competed with the running one for the cores (mt15
/// student, streaming, 2 threads: 18.0 ms per step with a pool per session, slower than
/// 1 thread's 12.3; 7.8 ms with the shared pool; `benches/runtime_latency.py`).
static ENV: OnceLock<Result<(Environment, usize), String>> = OnceLock::new();

fn env(threads: usize) -> Result<&'static (Environment, usize), BackendError> {
    let path = std::env::var_os("ORT_DYLIB_PATH").ok_or_else(|| BackendError::Load {
        backend: "ort",
        path: "ORT_DYLIB_PATH".into(),
        detail: "set ORT_DYLIB_PATH to libonnxruntime.so (the onnxruntime wheel ships one in onnxruntime/capi/)".into(),
    })?;
    let made = ENV.get_or_init(|| {
        let pool = GlobalThreadPoolOptions::default()
            .with_intra_threads(threads)
            .and_then(|p| p.with_inter_threads(1))
            .map_err(|e| e.to_string())?;
        let env = ort::init_from(&path)
            .map_err(|e| e.to_string())?
            .with_global_thread_pool(pool)
            .build()
            .map_err(|e| e.to_string())?;
        Ok((env, threads))
    });
    made.as_ref().map_err(|detail| BackendError::Load {
        backend: "ort",
        path: Path::new(&path).display().to_string(),
        detail: detail.clone(),
    })
}

impl OrtBackend {
    pub fn load(
        path: &Path,
        spec: &ModelSpec,
        symbols: &HashMap<String, usize>,
        opts: &BackendOptions,
    ) -> Result<OrtBackend, BackendError> {
        let threads = opts.threads.max(1);
        let (env, pool_threads) = env(threads)?;
        let err = |e: ort::Error| BackendError::Load {
            backend: "ort",
            path: path.display().to_string(),
            detail: e.to_string(),
        };
        let mut builder = Session::builder(env).map_err(err)?;
        if threads != *pool_threads {
            // Another thread count than the process's shared pool: a pool of its own, which
            // does not spin (it would compete with the shared one's threads).
            // (each step its own `?`: ort's builder errors carry the builder, too large to chain)
            let own = |e: ort::Error<_>| err(e.into());
            builder = builder.with_independent_thread_pool().map_err(own)?;
            builder = builder.with_intra_threads(threads).map_err(own)?;
            builder = builder.with_inter_threads(1).map_err(own)?;
            builder = builder.with_intra_op_spinning(false).map_err(own)?;
        }
        let session = builder.commit_from_file(path).map_err(err)?;
        let shapes = spec
            .inputs
            .iter()
            .map(|i| concrete_shape(&i.shape, symbols))
            .collect::<Result<_, _>>()?;
        let input_names = spec.inputs.iter().map(|i| i.name.clone()).collect();
        Ok(OrtBackend {
            session,
            shapes,
            input_names,
        })
    }
}

fn to_ort(t: Tensor) -> Result<DynValue, ort::Error> {
    let shape: Vec<i64> = t.shape.iter().map(|&d| d as i64).collect();
    Ok(match t.data {
        TensorData::F32(v) => OrtTensor::from_array((shape, v))?.into_dyn(),
        TensorData::U8(v) => OrtTensor::from_array((shape, v))?.into_dyn(),
        TensorData::I64(v) => OrtTensor::from_array((shape, v))?.into_dyn(),
    })
}

impl Backend for OrtBackend {
    fn name(&self) -> &'static str {
        "ort"
    }

    fn run(&mut self, inputs: Vec<Tensor>) -> Result<Vec<Tensor>, BackendError> {
        let run = |detail: String| BackendError::Run { backend: "ort", detail };
        if inputs.len() != self.shapes.len() {
            return Err(BackendError::Shape(format!(
                "{} inputs given, the model takes {}",
                inputs.len(),
                self.shapes.len()
            )));
        }
        for (i, (t, want)) in inputs.iter().zip(&self.shapes).enumerate() {
            if &t.shape != want {
                return Err(BackendError::Shape(format!(
                    "input {i}: shape {:?}, expected {want:?}",
                    t.shape
                )));
            }
        }
        let mut feeds = Vec::with_capacity(inputs.len());
        for (name, t) in self.input_names.iter().zip(inputs) {
            feeds.push((name.clone(), to_ort(t).map_err(|e| run(e.to_string()))?));
        }
        let outputs = self.session.run(feeds).map_err(|e| run(e.to_string()))?;
        let mut out = Vec::with_capacity(outputs.len());
        for (_, v) in outputs.iter() {
            if let Ok((shape, data)) = v.try_extract_tensor::<u8>() {
                out.push(Tensor::u8(shape.iter().map(|&d| d as usize).collect(), data.to_vec()));
                continue;
            }
            if let Ok((shape, data)) = v.try_extract_tensor::<i64>() {
                out.push(Tensor::i64(shape.iter().map(|&d| d as usize).collect(), data.to_vec()));
                continue;
            }
            let (shape, data) = v.try_extract_tensor::<f32>().map_err(|e| run(e.to_string()))?;
            out.push(Tensor::f32(shape.iter().map(|&d| d as usize).collect(), data.to_vec()));
        }
        Ok(out)
    }
}
