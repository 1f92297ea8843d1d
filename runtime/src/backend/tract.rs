//! tract-onnx backend. The model is optimised once for the concrete input shapes; one
//! `SimpleState` is kept and reused across steps. On a CPU with AVX-512F the convolutions
//! and the large constant-weight products run on our packed kernels (`crate::ops`),
//! split over a spinning pool of `threads` that every model of the process with that
//! thread count shares, and tract's own ops run on the calling thread. Elsewhere (or with
//! `MONOLIFT_TRACT_KERNELS=tract`) tract lowers everything itself and, with `threads > 1`,
//! runs its matrix products on a shared rayon pool (tract-linalg's `multithread-mm`).

use std::collections::HashMap;
use std::path::Path;

use tract_onnx::prelude::{
    self as tp, Datum, Framework, InferenceFact, InferenceModelExt, IntoTValue, IntoTensor, TValue, TVec,
};
use tract_onnx::tract_core::model::typed::TypedSimpleState;
use tract_onnx::tract_core::runtime::RunOptions;

use super::{concrete_shape, Backend, BackendError, BackendOptions};
use crate::tensor::{DType, Tensor, TensorData};
use monolift_artifact::manifest::ModelSpec;

pub struct TractBackend {
    state: TypedSimpleState,
    shapes: Vec<Vec<usize>>,
}

fn datum(dt: DType) -> tp::DatumType {
    match dt {
        DType::Float32 => f32::datum_type(),
        DType::Uint8 => u8::datum_type(),
        DType::Int64 => i64::datum_type(),
    }
}

impl TractBackend {
    pub fn load(
        path: &Path,
        spec: &ModelSpec,
        symbols: &HashMap<String, usize>,
        opts: &BackendOptions,
    ) -> Result<TractBackend, BackendError> {
        let err = |e: tp::TractError| BackendError::Load {
            backend: "tract",
            path: path.display().to_string(),
            detail: format!("{e:#}"),
        };
        let mut model = tract_onnx::onnx().model_for_path(path).map_err(err)?;
        let mut shapes = Vec::new();
        for (i, input) in spec.inputs.iter().enumerate() {
            let shape = concrete_shape(&input.shape, symbols)?;
            model = model
                .with_input_fact(i, InferenceFact::dt_shape(datum(input.dtype), shape.clone()))
                .map_err(err)?;
            shapes.push(shape);
        }
        let mut typed = model.into_typed().map_err(err)?;
        typed.declutter().map_err(err)?;
        // Our packed kernels take the convolutions and the large products and run them on
        // a spinning pool; tract's own ops then stay on the calling thread (its rayon pool
        // sleeps between ops and its wake-ups cost more than the second core gave).
        let cpu = crate::ops::enabled();
        let packed = cpu.is_some();
        let refused = |detail: String| BackendError::Load {
            backend: "tract",
            path: path.display().to_string(),
            detail,
        };
        let bf16 = if opts.bf16_products {
            super::bf16_products().map_err(refused)?;
            crate::ops::Avx512Bf16::detect()
        } else {
            crate::ops::bf16_requested().map_err(refused)?
        };
        if let Some(cpu) = cpu {
            crate::ops::replace_all(&mut typed, opts.threads, cpu, bf16).map_err(err)?;
        }
        typed.optimize().map_err(err)?;
        let mut run_opts = RunOptions::default();
        if opts.threads > 1 && !packed {
            run_opts.executor = Some(shared_executor(opts.threads));
        }
        let plan = typed.into_runnable_with_options(&run_opts).map_err(err)?;
        let state = plan.spawn().map_err(err)?;
        Ok(TractBackend { state, shapes })
    }
}

/// One rayon pool per thread count for the whole process: the two models of a streaming
/// policy run one after the other on the same threads instead of two pools' threads
/// competing for the cores.
fn shared_executor(threads: usize) -> tract_linalg::multithread::Executor {
    use std::sync::{Mutex, OnceLock};
    static POOLS: OnceLock<Mutex<HashMap<usize, tract_linalg::multithread::Executor>>> = OnceLock::new();
    let mut pools = POOLS
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|p| p.into_inner());
    pools
        .entry(threads)
        .or_insert_with(|| tract_linalg::multithread::Executor::multithread(threads))
        .clone()
}

fn to_tract(t: Tensor) -> Result<TValue, BackendError> {
    let bad = |e: tp::TractError| BackendError::Shape(format!("{e:#}"));
    let tensor = match t.data {
        TensorData::F32(v) => tp::Tensor::from_shape(&t.shape, &v).map_err(bad)?,
        TensorData::U8(v) => tp::Tensor::from_shape(&t.shape, &v).map_err(bad)?,
        TensorData::I64(v) => tp::Tensor::from_shape(&t.shape, &v).map_err(bad)?,
    };
    Ok(tensor.into_tvalue())
}

fn from_tract(v: TValue) -> Result<Tensor, BackendError> {
    let t = v.into_tensor();
    let shape = t.shape().to_vec();
    if t.datum_type() == u8::datum_type() {
        let view = t.to_plain_array_view::<u8>().map_err(|e| BackendError::Run {
            backend: "tract",
            detail: format!("{e}"),
        })?;
        return Ok(Tensor::u8(shape, view.iter().copied().collect()));
    }
    // An int64 output may come back as tract's symbolic dimension type (a Cast to int64
    // is lowered to TDim); either reads out as i64.
    if t.datum_type() == i64::datum_type() || t.datum_type() == tp::TDim::datum_type() {
        let bad = |e: tp::TractError| BackendError::Run {
            backend: "tract",
            detail: format!("{e}"),
        };
        let t = t.cast_to::<i64>().map_err(bad)?;
        let view = t.to_plain_array_view::<i64>().map_err(bad)?;
        return Ok(Tensor::i64(shape, view.iter().copied().collect()));
    }
    let view = t.to_plain_array_view::<f32>().map_err(|e| BackendError::Run {
        backend: "tract",
        detail: format!("non-f32 output: {e}"),
    })?;
    Ok(Tensor::f32(shape, view.iter().copied().collect()))
}

/// Time spent in one node of the optimised plan, summed over the profiled runs.
#[derive(Clone, Debug)]
pub struct NodeTime {
    pub id: usize,
    pub name: String,
    /// The optimised op's name (e.g. `Conv`, `EinSum`, `OptMatMul`).
    pub op: String,
    /// The op's own description (for a matmul: the kernel tract picked).
    pub info: Vec<String>,
    pub nanos: u128,
}

impl TractBackend {
    /// Run `runs` times on `inputs` (after one untimed warm-up run) and time every node of
    /// the optimised plan: where tract's time goes, for `examples/tract_profile.rs`.
    pub fn profile(&mut self, inputs: Vec<Tensor>, runs: usize) -> Result<Vec<NodeTime>, BackendError> {
        let tv: TVec<TValue> = inputs.into_iter().map(to_tract).collect::<Result<_, _>>()?;
        let run_err = |e: tp::TractError| BackendError::Run {
            backend: "tract",
            detail: format!("{e:#}"),
        };
        self.state.run(tv.clone()).map_err(run_err)?;
        let n = self.state.plan().model().nodes().len();
        let mut nanos = vec![0u128; n];
        for _ in 0..runs {
            self.state
                .run_plan_with_eval(tv.clone(), |ctx, state, node, input| {
                    let t0 = std::time::Instant::now();
                    let r = tract_onnx::tract_core::plan::eval(ctx, state, node, input);
                    nanos[node.id] += t0.elapsed().as_nanos();
                    r
                })
                .map_err(run_err)?;
        }
        let model = self.state.plan().model();
        Ok(model
            .nodes()
            .iter()
            .map(|node| NodeTime {
                id: node.id,
                name: node.name.clone(),
                op: node.op().name().to_string(),
                info: node.op().info().unwrap_or_default(),
                nanos: nanos[node.id],
            })
            .collect())
    }
}

impl Backend for TractBackend {
    fn name(&self) -> &'static str {
        "tract"
    }

    fn run(&mut self, inputs: Vec<Tensor>) -> Result<Vec<Tensor>, BackendError> {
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
                    "input {i}: shape {:?}, the model was planned for {want:?}",
                    t.shape
                )));
            }
        }
        let tv: TVec<TValue> = inputs.into_iter().map(to_tract).collect::<Result<_, _>>()?;
        let out = self.state.run(tv).map_err(|e| BackendError::Run {
            backend: "tract",
            detail: format!("{e:#}"),
        })?;
        out.into_iter().map(from_tract).collect()
    }
}

#[cfg(test)]
mod tests {
    use tract_linalg::multithread::Executor;

    #[test]
    fn models_of_one_thread_count_share_one_pool() {
        let pool = |e: Executor| match e {
            Executor::MultiThread(p) => p,
            other => panic!("not a private pool: {other:?}"),
        };
        let (a, b, c) = (
            pool(super::shared_executor(2)),
            pool(super::shared_executor(2)),
            pool(super::shared_executor(3)),
        );
        assert!(std::sync::Arc::ptr_eq(&a, &b));
        assert!(!std::sync::Arc::ptr_eq(&a, &c));
        assert_eq!((a.current_num_threads(), c.current_num_threads()), (2, 3));
    }
}
