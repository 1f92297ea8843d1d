//! Our tract ops: the packed AVX-512 kernels of [`kernels`] as tract ops, and the passes that put them
//! in place of tract's `Conv` and of its large constant-weight `EinSum`s before tract
//! lowers the model. They all run on the process's [`SpinPool`] for the backend's thread
//! count.
//!
//! The passes run on the decluttered model, so a convolution already carries whatever
//! tract folded into it (a preceding `Pad`, a following per-channel scale or bias), and
//! they only take what they run exactly: f32, group 1, NCHW, two spatial
//! axes, OIHW constant weights, a constant bias, concrete shapes; products `x · w` with a
//! constant `w` (any rank, its contracted axes first) of at least [`MIN_LINEAR_MACS`]
//! multiply-adds (all of the temporal model's projections). Further passes take the
//! serial work left around them: GroupNorm's statistics (`ReduceMean`, the
//! centred copy, the mean of squares) become one two-pass [`MeanVarOp`], max pooling a
//! [`MaxPoolOp`], softmax a [`SoftmaxOp`] with a vectorised exponential, and the bias Add
//! after a projection folds into its product. Anything else stays tract's.
//! `MONOLIFT_TRACT_KERNELS=tract` keeps every op tract's own (for A/B runs), as does a CPU
//! without AVX-512F. With bf16 products (a bf16 artifact, or `MONOLIFT_TRACT_KERNELS=bf16`;
//! AVX-512-BF16 only) the convolutions and products round their operands to bfloat16 and sum
//! in f32; the other ops are unchanged.

//!
//! One file per op, each with the pass that puts it in and its tests: [`conv`], [`linear`],
//! [`mean_var`], [`max_pool`], [`softmax`]; [`kernels`] holds the AVX-512 kernels, [`pool`] the
//! spinning pool they run on, and [`replace_all`] runs every pass and says what it replaced.
//! Nothing here is reachable without an [`Avx512`] token (the CPU was checked).

use std::fmt;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use tract_onnx::prelude::*;

pub mod conv;
pub mod kernels;
pub mod linear;
pub mod max_pool;
pub mod mean_var;
pub mod softmax;

use crate::pool::{share, shared_pool, SpinPool};
pub use kernels::{Avx512, Avx512Bf16};

/// Per-model scratch: the padded input and one column buffer per thread.
#[derive(Debug, Default)]
pub(crate) struct Buffers {
    pub(crate) padded: Vec<f32>,
    /// One per pool thread; the mutex only hands each thread its own buffer.
    pub(crate) columns: Vec<Mutex<Vec<f32>>>,
}

/// An op's [`Buffers`], shared by its clones; not part of what makes two ops equal.
#[derive(Debug, Default, Clone)]
pub(crate) struct Scratch(pub(crate) Arc<Mutex<Buffers>>);

impl PartialEq for Scratch {
    fn eq(&self, _: &Scratch) -> bool {
        true
    }
}
impl Eq for Scratch {}

/// The output pointer, shared by the threads that write disjoint panels of it.
pub(crate) struct OutPtr(pub(crate) *mut f32);
// SAFETY: every thread writes only the columns of its own panels (`Pool::each`).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

/// The process's [`SpinPool`] for an op's thread count. Ops compare equal whatever their
/// pool (tract compares ops when it dedups the graph; the pool is how they run, not what).
#[derive(Debug, Clone)]
pub(crate) struct Pool(Arc<SpinPool>);

impl Pool {
    pub(crate) fn new(threads: usize) -> Pool {
        Pool(shared_pool(threads))
    }

    pub(crate) fn threads(&self) -> usize {
        self.0.threads()
    }

    /// `f(t, items)` for each thread `t`, the items `0..n` split in contiguous runs.
    pub(crate) fn each(&self, n: usize, f: &(dyn Fn(usize, std::ops::Range<usize>) + Sync)) {
        let threads = self.threads();
        if threads == 1 {
            return f(0, 0..n);
        }
        self.0.run(&|t| f(t, share(n, t, threads)));
    }
}

impl PartialEq for Pool {
    fn eq(&self, _: &Pool) -> bool {
        true
    }
}
impl Eq for Pool {}

pub(crate) static REPLACED: AtomicUsize = AtomicUsize::new(0);

/// Ops the passes have replaced in this process so far (tests check that a model they
/// compare against onnxruntime really ran our kernels).
pub fn replaced_total() -> usize {
    REPLACED.load(Ordering::Relaxed)
}

/// The passes' proof of AVX-512F, if they are on: AVX-512F present and not turned off by
/// `MONOLIFT_TRACT_KERNELS=tract`. Every `replace_*` takes it, so no packed op can be put
/// into a graph on a CPU without the instructions its kernels use.
pub fn enabled() -> Option<Avx512> {
    Avx512::detect().filter(|_| {
        std::env::var("MONOLIFT_TRACT_KERNELS")
            .map(|v| v != "tract")
            .unwrap_or(true)
    })
}

/// `MONOLIFT_TRACT_KERNELS=bf16`: our kernels with bf16 products in the convolutions and the
/// large products (f32 sums; everything else f32), on any float32 artifact — for measuring
/// what bf16 gives before an artifact records that precision. An error where the CPU has no
/// AVX-512-BF16 (or no AVX-512F: the kernels it would change are not running): never a
/// silent f32 run.
pub fn bf16_requested() -> Result<Option<Avx512Bf16>, String> {
    if std::env::var("MONOLIFT_TRACT_KERNELS").as_deref() != Ok("bf16") {
        return Ok(None);
    }
    match (Avx512::detect(), Avx512Bf16::detect()) {
        (Some(_), Some(t)) => Ok(Some(t)),
        _ => Err("MONOLIFT_TRACT_KERNELS=bf16 needs AVX-512F and AVX-512-BF16, which this CPU lacks".into()),
    }
}

/// Puts `op_for`'s op, fed by the node's first input, in place of every node it gives one
/// for; returns how many.
pub(crate) fn replace_each<O: TypedOp>(
    model: &mut TypedModel,
    op_for: impl Fn(&TypedModel, &TypedNode) -> TractResult<Option<O>>,
) -> TractResult<usize> {
    let mut replaced = 0;
    for id in model.eval_order()? {
        let node = &model.nodes[id];
        let Some(op) = op_for(model, node)? else {
            continue;
        };
        let patch = TypedModelPatch::replace_single_op(model, node, &node.inputs[..1], op)?;
        patch.apply(model)?;
        replaced += 1;
    }
    REPLACED.fetch_add(replaced, Ordering::Relaxed);
    Ok(replaced)
}

/// What [`replace_all`] put in place of tract's ops, by op.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Report {
    pub convolutions: usize,
    pub linears: usize,
    pub mean_vars: usize,
    pub max_pools: usize,
    pub softmaxes: usize,
}

impl Report {
    pub fn total(&self) -> usize {
        self.convolutions + self.linears + self.mean_vars + self.max_pools + self.softmaxes
    }
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} convolutions, {} products, {} GroupNorm statistics, {} max poolings, {} softmaxes",
            self.convolutions, self.linears, self.mean_vars, self.max_pools, self.softmaxes
        )
    }
}

/// Every pass, in the order the tract backend runs them, on `threads` threads of the
/// process's [`shared_pool`]; with `bf16`, the convolutions and products run bf16 products
/// (f32 sums), everything else stays f32.
pub fn replace_all(
    model: &mut TypedModel,
    threads: usize,
    cpu: Avx512,
    bf16: Option<Avx512Bf16>,
) -> TractResult<Report> {
    Ok(Report {
        convolutions: conv::replace_convolutions(model, threads, cpu, bf16)?,
        linears: linear::replace_linears(model, threads, cpu, bf16)?,
        mean_vars: mean_var::replace_mean_var(model, threads, cpu)?,
        max_pools: max_pool::replace_max_pools(model, threads, cpu)?,
        softmaxes: softmax::replace_softmaxes(model, threads, cpu)?,
    })
}

#[cfg(test)]
pub(crate) mod testing {
    use super::*;
    use tract_onnx::prelude::Tensor as TTensor;

    /// Runs `model` once lowered by tract alone and once with our passes (`threads`), on
    /// the same input; returns (how many ops ours replaced, max |difference|).
    pub(crate) fn ours_vs_tract(model: TypedModel, input: TTensor, threads: usize) -> (usize, f32) {
        ours_vs_tract_with(model, input, threads, None)
    }

    /// [`ours_vs_tract`] with our convolutions and products running bf16 products if `bf16`.
    pub(crate) fn ours_vs_tract_with(
        model: TypedModel,
        input: TTensor,
        threads: usize,
        bf16: Option<Avx512Bf16>,
    ) -> (usize, f32) {
        let cpu = Avx512::detect().expect("callers skip on a CPU without AVX-512F");
        let run = |m: TypedModel| -> Vec<f32> {
            let out = m
                .into_runnable()
                .unwrap()
                .run(tvec!(input.clone().into_tvalue()))
                .unwrap();
            out.iter()
                .flat_map(|o| o.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().to_vec())
                .collect()
        };
        let want = run(model.clone().into_optimized().unwrap());
        let mut ours = model.into_decluttered().unwrap();
        let n = replace_all(&mut ours, threads, cpu, bf16).unwrap().total();
        ours.optimize().unwrap();
        let got = run(ours);
        assert_eq!(want.len(), got.len());
        (n, want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max))
    }
}
