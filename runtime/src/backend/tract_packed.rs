//! The packed AVX-512 kernels of [`super::conv`] as tract ops, and the passes that put them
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
//! without AVX-512F.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use tract_onnx::prelude::{Tensor as TTensor, *};
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::nn::DataFormat;

use super::conv::{Avx512, ConvGeometry, PackedConv, PackedLinear};
use super::pool::{share, shared_pool, SpinPool};

/// Per-model scratch: the padded input and one column buffer per thread.
#[derive(Debug, Default)]
struct Buffers {
    padded: Vec<f32>,
    /// One per pool thread; the mutex only hands each thread its own buffer.
    columns: Vec<Mutex<Vec<f32>>>,
}

/// An op's [`Buffers`], shared by its clones; not part of what makes two ops equal.
#[derive(Debug, Default, Clone)]
struct Scratch(Arc<Mutex<Buffers>>);

impl PartialEq for Scratch {
    fn eq(&self, _: &Scratch) -> bool {
        true
    }
}
impl Eq for Scratch {}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PackedConvOp {
    conv: Arc<PackedConv>,
    /// Images in the batch, each convolved in turn.
    batch: usize,
    scratch: Scratch,
    pool: Pool,
}

/// The output pointer, shared by the threads that write disjoint panels of it.
struct OutPtr(*mut f32);
// SAFETY: every thread writes only the columns of its own panels (`Pool::each`).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

/// The process's [`SpinPool`] for an op's thread count. Ops compare equal whatever their
/// pool (tract compares ops when it dedups the graph; the pool is how they run, not what).
#[derive(Debug, Clone)]
struct Pool(Arc<SpinPool>);

impl Pool {
    fn new(threads: usize) -> Pool {
        Pool(shared_pool(threads))
    }

    fn threads(&self) -> usize {
        self.0.threads()
    }

    /// `f(t, items)` for each thread `t`, the items `0..n` split in contiguous runs.
    fn each(&self, n: usize, f: &(dyn Fn(usize, std::ops::Range<usize>) + Sync)) {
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

impl Op for PackedConvOp {
    fn name(&self) -> StaticName {
        "MonoLiftPackedConv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let g = &self.conv.geo;
        Ok(vec![format!(
            "{}→{} {}×{} stride {:?} pad {:?} on {}×{} → {}×{} (m {} k {} n {})",
            g.c_in,
            g.c_out,
            g.kh,
            g.kw,
            g.stride,
            g.pad_before,
            g.h,
            g.w,
            g.h_out,
            g.w_out,
            g.c_out,
            g.k(),
            g.n()
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for PackedConvOp {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let conv = &*self.conv;
        let g = &conv.geo;
        let x = inputs[0].try_as_plain_ram()?.as_slice::<f32>()?;
        let (image_in, image_out) = (g.c_in * g.h * g.w, g.c_out * g.n());
        ensure!(
            x.len() == self.batch * image_in,
            "MonoLiftPackedConv: input of {} values",
            x.len()
        );
        // SAFETY: every element is written below (all panels of all rows of all images).
        let mut out =
            unsafe { TTensor::uninitialized::<f32>(&[self.batch, g.c_out, g.h_out, g.w_out])? };
        let base = out
            .try_as_plain_ram_mut()?
            .as_slice_mut::<f32>()?
            .as_mut_ptr();
        let mut guard = self.scratch.0.lock().unwrap_or_else(|p| p.into_inner());
        let Buffers { padded, columns } = &mut *guard;
        let threads = self.pool.threads();
        if columns.len() < threads {
            columns.resize_with(threads, || Mutex::new(vec![0.0; conv.scratch_len()]));
        }
        padded.resize(conv.padded_len(), 0.0);
        for (b, image) in x.chunks_exact(image_in).enumerate() {
            conv.pad_input(image, padded);
            // SAFETY: image b's output starts b · image_out floats in.
            let ptr = OutPtr(unsafe { base.add(b * image_out) });
            let (padded, columns, ptr) = (&*padded, &*columns, &ptr);
            self.pool.each(conv.n_panels(), &|t, panels| {
                let mut cols = columns[t].lock().unwrap_or_else(|p| p.into_inner());
                // SAFETY: the threads' panels are disjoint; the pass checked AVX-512F.
                unsafe { conv.run_panels(padded, panels, &mut cols, ptr.0) };
            });
        }
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for PackedConvOp {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let g = &self.conv.geo;
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type());
        Ok(tvec!(f32::fact([self.batch, g.c_out, g.h_out, g.w_out])))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        Ok(tvec!((
            Cost::FMA(f32::datum_type()),
            (self.batch * self.conv.geo.macs()).to_dim()
        )))
    }

    as_op!();
}

static REPLACED: AtomicUsize = AtomicUsize::new(0);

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

/// The op for one node, or `None` where the convolution is outside what it runs exactly.
fn packed_for(
    model: &TypedModel,
    node: &TypedNode,
    threads: usize,
) -> TractResult<Option<PackedConvOp>> {
    let Some(op) = node.op_as::<Conv>() else {
        return Ok(None);
    };
    if op.q_params.is_some()
        || op.group != 1
        || op.kernel_fmt != KernelFormat::OIHW
        || node.inputs.len() != 3
    {
        return Ok(None);
    }
    let ps = &op.pool_spec;
    if ps.data_format != DataFormat::NCHW || ps.rank() != 2 {
        return Ok(None);
    }
    let x = model.outlet_fact(node.inputs[0])?;
    let Some(shape) = x.shape.as_concrete() else {
        return Ok(None);
    };
    if x.datum_type != f32::datum_type() || shape.len() != 4 || shape[0] == 0 {
        return Ok(None);
    }
    let (Some(w), Some(b)) = (
        model.outlet_fact(node.inputs[1])?.konst.clone(),
        model.outlet_fact(node.inputs[2])?.konst.clone(),
    ) else {
        return Ok(None);
    };
    let (c_in, h, wd) = (shape[1], shape[2], shape[3]);
    if w.datum_type() != f32::datum_type()
        || w.shape()
            != [
                ps.output_channels,
                c_in,
                ps.kernel_shape[0],
                ps.kernel_shape[1],
            ]
    {
        return Ok(None);
    }
    let c_out = ps.output_channels;
    let bias: Vec<f32> = match b.cast_to::<f32>()?.try_as_plain_ram()?.as_slice::<f32>()? {
        [] => vec![],
        [v] => vec![*v; c_out],
        v if v.len() == c_out => v.to_vec(),
        _ => return Ok(None),
    };
    let pads = ps.computed_padding(&[h, wd]);
    let geo = ConvGeometry {
        c_in,
        h,
        w: wd,
        c_out,
        kh: ps.kernel_shape[0],
        kw: ps.kernel_shape[1],
        stride: (ps.stride(0), ps.stride(1)),
        dilation: (ps.dilation(0), ps.dilation(1)),
        pad_before: (pads[0].pad_before, pads[1].pad_before),
        h_out: pads[0].convoluted,
        w_out: pads[1].convoluted,
    };
    let conv = match PackedConv::new(geo, w.try_as_plain_ram()?.as_slice::<f32>()?, &bias) {
        Ok(c) => c,
        Err(_) => return Ok(None),
    };
    Ok(Some(PackedConvOp {
        conv: Arc::new(conv),
        batch: shape[0],
        scratch: Default::default(),
        pool: Pool::new(threads),
    }))
}

/// Replaces every convolution [`packed_for`] accepts, to run on `threads` threads of the
/// process's [`shared_pool`]; returns how many it replaced.
pub fn replace_convolutions(model: &mut TypedModel, threads: usize, _cpu: Avx512) -> TractResult<usize> {
    replace_each(model, |m, node| packed_for(m, node, threads))
}

/// Puts `op_for`'s op, fed by the node's first input, in place of every node it gives one
/// for; returns how many.
fn replace_each<O: TypedOp>(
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

/// A product with a constant right-hand side, `x (m × k) · w (k × n)`, on the pool.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PackedLinearOp {
    lin: Arc<PackedLinear>,
    out_shape: TVec<usize>,
    pool: Pool,
}

impl Op for PackedLinearOp {
    fn name(&self) -> StaticName {
        "MonoLiftPackedLinear".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "m {} k {} n {} → {:?}",
            self.lin.m, self.lin.k, self.lin.n, self.out_shape
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for PackedLinearOp {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let lin = &*self.lin;
        let x = inputs[0].try_as_plain_ram()?.as_slice::<f32>()?;
        ensure!(
            x.len() == lin.m * lin.k,
            "MonoLiftPackedLinear: input of {} values",
            x.len()
        );
        // SAFETY: every element is written below (all row panels, all columns).
        let mut out = unsafe { TTensor::uninitialized::<f32>(&self.out_shape)? };
        let ptr = OutPtr(
            out.try_as_plain_ram_mut()?
                .as_slice_mut::<f32>()?
                .as_mut_ptr(),
        );
        let ptr = &ptr;
        self.pool
            .each(lin.m_panels() * lin.n_panels(), &|_, tiles| {
                // SAFETY: the threads' tiles are disjoint; the pass checked AVX-512F.
                unsafe { lin.run_tiles(x, tiles, ptr.0) };
            });
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for PackedLinearOp {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type());
        Ok(tvec!(f32::fact(&*self.out_shape)))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        Ok(tvec!((
            Cost::FMA(f32::datum_type()),
            self.lin.macs().to_dim()
        )))
    }

    as_op!();
}

/// Products below this many multiply-adds stay tract's (the pool dispatch and the op's
/// own output would outweigh them). Every constant-weight product of the student's
/// temporal model is above it: the K/V projections over the 257 memory tokens (16.8M) and
/// the few-token ones (9 rows: q/k/v/out 0.59M, feed-forward 2.4M). The few-token ones read
/// each weight matrix once per step and are memory-bound; the kernel prefetches its
/// weight panel ahead, and with it they beat tract's (temporal model 7.8–8.6 vs 8.7–12.4 ms
/// on one thread, 7.4 vs 9.3 ms on two, alternated runs of tract_profile).
const MIN_LINEAR_MACS: usize = 256 << 10;

/// The op for an `EinSum` that is a plain `x · w` with `w` constant: every axis but m, k
/// and n of size 1, `x`'s non-unit axes (m, k) and the output's (m, n), in that order.
fn linear_for(
    model: &TypedModel,
    node: &TypedNode,
    threads: usize,
) -> TractResult<Option<PackedLinearOp>> {
    let Some(op) = node.op_as::<EinSum>() else {
        return Ok(None);
    };
    if op.q_params.is_some() || op.operating_dt != f32::datum_type() || node.inputs.len() != 2 {
        return Ok(None);
    }
    let (xf, wf) = (
        model.outlet_fact(node.inputs[0])?,
        model.outlet_fact(node.inputs[1])?,
    );
    let (Some(xs), Some(w), Some(os)) = (
        xf.shape.as_concrete(),
        wf.konst.clone(),
        node.outputs[0].fact.shape.as_concrete(),
    ) else {
        return Ok(None);
    };
    if xf.datum_type != f32::datum_type() || w.datum_type() != f32::datum_type() {
        return Ok(None);
    }
    let ws = w.shape();
    // Each non-unit axis is an m axis (x and output), a contracted k axis (x and w) or an
    // n axis (w and output); axes of size 1 may sit anywhere in x or the output.
    // (position in x, in w, in output) per kind.
    let (mut ms, mut ks, mut ns) = (vec![], vec![], vec![]);
    for axis in op.axes.iter_all_axes() {
        let (i0, i1, o) = (
            axis.inputs[0].as_slice(),
            axis.inputs[1].as_slice(),
            axis.outputs[0].as_slice(),
        );
        let dim = i0
            .first()
            .map(|&p| xs[p])
            .or(i1.first().map(|&p| ws[p]))
            .or(o.first().map(|&p| os[p]));
        match (i0, i1, o) {
            (&[x], &[], &[y]) => ms.push((x, y)),
            (&[x], &[v], &[]) => ks.push((x, v)),
            (&[], &[v], &[y]) => ns.push((v, y)),
            (_, &[], _) if dim == Some(1) && i0.len() <= 1 && o.len() <= 1 => {}
            _ => return Ok(None),
        }
    }
    let dims = |shape: &[usize], at: &mut dyn Iterator<Item = usize>| {
        at.map(|p| shape[p]).product::<usize>()
    };
    let (m, k, n) = (
        dims(xs, &mut ms.iter().map(|a| a.0)),
        dims(xs, &mut ks.iter().map(|a| a.0)),
        dims(ws, &mut ns.iter().map(|a| a.0)),
    );
    // In memory x must be m × k, w k × n and the output m × n. Only non-unit axes count:
    // sorted by their place in the first tensor, their places in the second must rise too
    // (the same order), and every axis of the first group must precede every one of the
    // second in the tensor holding both.
    let big = |pairs: &[(usize, usize)], shape: &[usize]| -> Vec<(usize, usize)> {
        let mut v: Vec<(usize, usize)> =
            pairs.iter().copied().filter(|a| shape[a.0] != 1).collect();
        v.sort();
        v
    };
    let rising = |v: &[(usize, usize)]| v.windows(2).all(|p| p[0].1 < p[1].1);
    let before = |a: &[usize], b: &[usize]| match (a.iter().max(), b.iter().min()) {
        (Some(x), Some(y)) => x < y,
        _ => true,
    };
    let (bm, bk, bn) = (big(&ms, xs), big(&ks, xs), big(&ns, ws));
    let firsts = |v: &[(usize, usize)]| v.iter().map(|a| a.0).collect::<Vec<_>>();
    let seconds = |v: &[(usize, usize)]| v.iter().map(|a| a.1).collect::<Vec<_>>();
    if ks.is_empty()
        || ns.is_empty()
        || !rising(&bm)
        || !rising(&bk)
        || !rising(&bn)
        || !before(&firsts(&bm), &firsts(&bk))
        || !before(&seconds(&bk), &firsts(&bn))
        || !before(&seconds(&bm), &seconds(&bn))
    {
        return Ok(None);
    }
    if m * k * n < MIN_LINEAR_MACS {
        return Ok(None);
    }
    let lin = match PackedLinear::new(m, k, n, w.try_as_plain_ram()?.as_slice::<f32>()?) {
        Ok(l) => l,
        Err(_) => return Ok(None),
    };
    Ok(Some(PackedLinearOp {
        lin: Arc::new(lin),
        out_shape: os.into(),
        pool: Pool::new(threads),
    }))
}

/// Replaces every large constant-weight product [`linear_for`] accepts; returns how many.
pub fn replace_linears(model: &mut TypedModel, threads: usize, _cpu: Avx512) -> TractResult<usize> {
    let mut replaced = 0;
    for id in model.eval_order()? {
        let node = &model.nodes[id];
        let Some(mut op) = linear_for(model, node, threads)? else {
            continue;
        };
        // The bias Add that follows a projection: folded into the product's store.
        let mut last = OutletId::new(id, 0);
        if let Some((add, bias)) = bias_add_after(model, last, op.lin.n, &op.out_shape) {
            let lin = (*op.lin)
                .clone()
                .with_bias(&bias)
                .map_err(|e| format_err!("{e}"))?;
            op.lin = Arc::new(lin);
            last = OutletId::new(add, 0);
        }
        let mut patch = TypedModelPatch::default();
        let tap = patch.tap_model(model, node.inputs[0])?;
        let out = patch.wire_node(&node.name, op, &[tap])?;
        patch.shunt_outside(model, last, out[0])?;
        patch.apply(model)?;
        replaced += 1;
    }
    REPLACED.fetch_add(replaced, Ordering::Relaxed);
    Ok(replaced)
}

/// The node adding a constant per-column bias (`n` values, every other axis 1) to `outlet`,
/// its only consumer, with the same output shape; and the bias.
fn bias_add_after(
    model: &TypedModel,
    outlet: OutletId,
    n: usize,
    shape: &[usize],
) -> Option<(usize, Vec<f32>)> {
    let succ = model.outlet_successors(outlet);
    if succ.len() != 1 || model.outputs.contains(&outlet) {
        return None;
    }
    let add = &model.nodes[succ[0].node];
    if add.op.name() != "Add" || add.inputs.len() != 2 {
        return None;
    }
    let other = add.inputs[1 - succ[0].slot];
    let bias = model.outlet_fact(other).ok()?.konst.clone()?;
    let bs = bias.shape();
    let out = add.outputs[0].fact.shape.as_concrete()?;
    if bias.datum_type() != f32::datum_type()
        || out != shape
        || bs.last() != Some(&n)
        || bs.iter().rev().skip(1).any(|d| *d != 1)
        || bs.len() > shape.len()
    {
        return None;
    }
    Some((
        add.id,
        bias.try_as_plain_ram()
            .ok()?
            .as_slice::<f32>()
            .ok()?
            .to_vec(),
    ))
}

/// `mean` and `var` over the last axis of a `rows × len` tensor: what GroupNorm's
/// `ReduceMean → Sub → ReduceMean(square)` computes, in two read-only passes where tract
/// makes three and a full-size centred copy. Two-pass like tract's (centred squares, not
/// E[x²] − E[x]²), summed in 16 lanes; rows split over the pool.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MeanVarOp {
    shape: TVec<usize>,
    pool: Pool,
}

impl Op for MeanVarOp {
    fn name(&self) -> StaticName {
        "MonoLiftMeanVar".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("over the last axis of {:?}", self.shape)])
    }

    op_as_typed_op!();
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn mean_var_row(x: &[f32]) -> (f32, f32) {
    let mut lanes = [0f32; 16];
    let chunks = x.chunks_exact(16);
    let tail: f32 = chunks.remainder().iter().sum();
    for c in chunks {
        for (l, v) in lanes.iter_mut().zip(c) {
            *l += v;
        }
    }
    let mean = (lanes.iter().sum::<f32>() + tail) / x.len() as f32;
    let mut lanes = [0f32; 16];
    let chunks = x.chunks_exact(16);
    let tail: f32 = chunks
        .remainder()
        .iter()
        .map(|v| (v - mean) * (v - mean))
        .sum();
    for c in chunks {
        for (l, v) in lanes.iter_mut().zip(c) {
            *l += (v - mean) * (v - mean);
        }
    }
    (mean, (lanes.iter().sum::<f32>() + tail) / x.len() as f32)
}

#[cfg(not(target_arch = "x86_64"))]
fn mean_var_row(_: &[f32]) -> (f32, f32) {
    unreachable!("the passes run only where supported() is true")
}

impl EvalOp for MeanVarOp {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let x = inputs[0].try_as_plain_ram()?.as_slice::<f32>()?;
        let len = *self.shape.last().unwrap_or(&1);
        ensure!(
            len > 0 && x.len() % len == 0,
            "MonoLiftMeanVar: input of {} values",
            x.len()
        );
        let rows = x.len() / len;
        let mut stat_shape = self.shape.clone();
        *stat_shape.last_mut().unwrap() = 1;
        // SAFETY: every row's mean and variance is written below.
        let (mut mean, mut var) = unsafe {
            (
                TTensor::uninitialized::<f32>(&stat_shape)?,
                TTensor::uninitialized::<f32>(&stat_shape)?,
            )
        };
        let pm = OutPtr(
            mean.try_as_plain_ram_mut()?
                .as_slice_mut::<f32>()?
                .as_mut_ptr(),
        );
        let pv = OutPtr(
            var.try_as_plain_ram_mut()?
                .as_slice_mut::<f32>()?
                .as_mut_ptr(),
        );
        let (pm, pv) = (&pm, &pv);
        self.pool.each(rows, &|_, range| {
            for r in range {
                // SAFETY: the pass runs only with AVX-512F; row r is this thread's alone.
                unsafe {
                    let (m, v) = mean_var_row(&x[r * len..(r + 1) * len]);
                    *pm.0.add(r) = m;
                    *pv.0.add(r) = v;
                }
            }
        });
        Ok(tvec!(mean.into_tvalue(), var.into_tvalue()))
    }
}

impl TypedOp for MeanVarOp {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type());
        let mut shape = self.shape.clone();
        *shape.last_mut().unwrap() = 1;
        Ok(tvec!(f32::fact(&*shape), f32::fact(&*shape)))
    }

    as_op!();
}

/// Replaces each `m = ReduceMean(x); v = ReduceMeanOfSquares(x − m)` over the last axis of
/// a concrete f32 tensor, where the centred `x − m` feeds nothing else, by one
/// [`MeanVarOp`]; returns how many.
pub fn replace_mean_var(model: &mut TypedModel, threads: usize, _cpu: Avx512) -> TractResult<usize> {
    use tract_onnx::tract_core::ops::nn::{Reduce, Reducer};
    let last_axis_reduce =
        |node: &TypedNode, reducer: Reducer, model: &TypedModel| -> Option<TVec<usize>> {
            let r = node.op_as::<Reduce>()?;
            let fact = model.outlet_fact(node.inputs[0]).ok()?;
            let shape = fact.shape.as_concrete()?;
            (r.reducer == reducer
                && fact.datum_type == f32::datum_type()
                && r.axes.as_slice() == [shape.len() - 1])
            .then(|| shape.into())
        };
    let mut replaced = 0;
    for id in model.eval_order()? {
        let mean = &model.nodes[id];
        let Some(shape) = last_axis_reduce(mean, Reducer::Mean, model) else {
            continue;
        };
        let x = mean.inputs[0];
        // The Sub(x, mean) whose only consumer is the mean of squares.
        let found = model
            .outlet_successors(OutletId::new(id, 0))
            .iter()
            .find_map(|s| {
                let sub = &model.nodes[s.node];
                let ok =
                    sub.op.name() == "Sub" && sub.inputs.as_slice() == [x, OutletId::new(id, 0)];
                let succ = model.outlet_successors(OutletId::new(sub.id, 0));
                (ok && succ.len() == 1).then(|| succ[0].node)
            });
        let Some(sq) = found else { continue };
        if last_axis_reduce(&model.nodes[sq], Reducer::MeanOfSquares, model).as_ref()
            != Some(&shape)
        {
            continue;
        }
        let mut patch = TypedModelPatch::default();
        let tap = patch.tap_model(model, x)?;
        let op = MeanVarOp {
            shape,
            pool: Pool::new(threads),
        };
        let outs = patch.wire_node(format!("{}.mean_var", mean.name), op, &[tap])?;
        patch.shunt_outside(model, OutletId::new(id, 0), outs[0])?;
        patch.shunt_outside(model, OutletId::new(sq, 0), outs[1])?;
        patch.apply(model)?;
        replaced += 1;
    }
    REPLACED.fetch_add(replaced, Ordering::Relaxed);
    Ok(replaced)
}

/// 2-D max pooling over NCHW f32 (padding never wins: padded taps are skipped), planes
/// split over the pool. tract's took 0.5–0.8 ms for the stem's 3×3/2 pooling of
/// 64 × 64 × 64 here.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MaxPoolOp {
    /// n, c, h, w of the input; h_out, w_out.
    input: [usize; 4],
    out_hw: [usize; 2],
    kernel: [usize; 2],
    stride: [usize; 2],
    pad_before: [usize; 2],
    /// Input rows / columns `[start, end)` each output row / column covers (padding cut).
    row_spans: Vec<(u32, u32)>,
    col_spans: Vec<(u32, u32)>,
    pool: Pool,
}

impl Op for MaxPoolOp {
    fn name(&self) -> StaticName {
        "MonoLiftMaxPool".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{:?} kernel {:?} stride {:?} pad {:?} → {:?}",
            self.input, self.kernel, self.stride, self.pad_before, self.out_hw
        )])
    }

    op_as_typed_op!();
}

/// `max` that keeps a NaN (as tract's and onnxruntime's pooling do), so a NaN upstream
/// still reaches the runtime's non-finite check.
#[inline(always)]
fn nan_max(a: f32, b: f32) -> f32 {
    if b > a || b.is_nan() {
        b
    } else {
        a
    }
}

impl MaxPoolOp {
    /// One input plane (`h × w`) into one output plane: the maximum along each input row
    /// for every output column into `rows` (`h × w_out`), then down the kernel's rows.
    ///
    /// # Safety
    /// On x86-64 the CPU must have AVX-512F (the passes run only where it does).
    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f"))]
    unsafe fn plane(&self, x: &[f32], out: &mut [f32], rows: &mut [f32]) {
        let [_, _, h, w] = self.input;
        let wo = self.out_hw[1];
        let kw = self.kernel[1];
        for y in 0..h {
            let src = &x[y * w..(y + 1) * w];
            let dst = &mut rows[y * wo..(y + 1) * wo];
            for (d, &(x0, x1)) in dst.iter_mut().zip(&self.col_spans) {
                let (x0, x1) = (x0 as usize, x1 as usize);
                *d = if kw == 3 && x1 - x0 == 3 {
                    // The stem's 3-wide window, away from the border.
                    nan_max(nan_max(src[x0], src[x0 + 1]), src[x0 + 2])
                } else {
                    src[x0..x1]
                        .iter()
                        .fold(f32::NEG_INFINITY, |m, &v| nan_max(m, v))
                };
            }
        }
        for (oy, &(y0, y1)) in self.row_spans.iter().enumerate() {
            let (y0, y1) = (y0 as usize, y1 as usize);
            let o = &mut out[oy * wo..(oy + 1) * wo];
            o.fill(f32::NEG_INFINITY);
            for y in y0..y1 {
                for (a, &b) in o.iter_mut().zip(&rows[y * wo..(y + 1) * wo]) {
                    *a = nan_max(*a, b);
                }
            }
        }
    }
}

impl EvalOp for MaxPoolOp {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let x = inputs[0].try_as_plain_ram()?.as_slice::<f32>()?;
        let [n, c, h, w] = self.input;
        let [ho, wo] = self.out_hw;
        ensure!(
            x.len() == n * c * h * w,
            "MonoLiftMaxPool: input of {} values",
            x.len()
        );
        let planes = n * c;
        // SAFETY: every plane is written below.
        let mut out = unsafe { TTensor::uninitialized::<f32>(&[n, c, ho, wo])? };
        let ptr = OutPtr(
            out.try_as_plain_ram_mut()?
                .as_slice_mut::<f32>()?
                .as_mut_ptr(),
        );
        let ptr = &ptr;
        self.pool.each(planes, &|_, range| {
            let mut rows = vec![0f32; h * wo];
            for p in range {
                // SAFETY: plane p of the output is this thread's alone.
                let o = unsafe { std::slice::from_raw_parts_mut(ptr.0.add(p * ho * wo), ho * wo) };
                // SAFETY: the passes run only where AVX-512F is present.
                unsafe { self.plane(&x[p * h * w..(p + 1) * h * w], o, &mut rows) };
            }
        });
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for MaxPoolOp {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type());
        let [n, c, _, _] = self.input;
        Ok(tvec!(f32::fact([n, c, self.out_hw[0], self.out_hw[1]])))
    }

    as_op!();
}

/// Replaces every f32 NCHW 2-D max pooling without index output or dilation; returns how
/// many.
pub fn replace_max_pools(model: &mut TypedModel, threads: usize, _cpu: Avx512) -> TractResult<usize> {
    replace_each(model, |model, node| max_pool_for(model, node, threads))
}

fn max_pool_for(
    model: &TypedModel,
    node: &TypedNode,
    threads: usize,
) -> TractResult<Option<MaxPoolOp>> {
    use tract_onnx::tract_core::ops::cnn::MaxPool;
    let Some(mp) = node.op_as::<MaxPool>() else {
        return Ok(None);
    };
    let ps = &mp.pool_spec;
    let fact = model.outlet_fact(node.inputs[0])?;
    let Some(shape) = fact.shape.as_concrete() else {
        return Ok(None);
    };
    if mp.with_index_outputs.is_some()
        || ps.data_format != DataFormat::NCHW
        || ps.rank() != 2
        || shape.len() != 4
        || fact.datum_type != f32::datum_type()
        || ps.dilation(0) != 1
        || ps.dilation(1) != 1
    {
        return Ok(None);
    }
    let pads = ps.computed_padding(&shape[2..]);
    let spans = |axis: usize| -> Vec<(u32, u32)> {
        let len = shape[2 + axis] as isize;
        (0..pads[axis].convoluted)
            .map(|o| {
                let start = (o * ps.stride(axis)) as isize - pads[axis].pad_before as isize;
                let end = (start + ps.kernel_shape[axis] as isize).min(len);
                (
                    start.clamp(0, len) as u32,
                    end.max(start.clamp(0, len)) as u32,
                )
            })
            .collect()
    };
    let op = MaxPoolOp {
        row_spans: spans(0),
        col_spans: spans(1),
        input: [shape[0], shape[1], shape[2], shape[3]],
        out_hw: [pads[0].convoluted, pads[1].convoluted],
        kernel: [ps.kernel_shape[0], ps.kernel_shape[1]],
        stride: [ps.stride(0), ps.stride(1)],
        pad_before: [pads[0].pad_before, pads[1].pad_before],
        pool: Pool::new(threads),
    };
    Ok(Some(op))
}

/// Softmax over the last axis of an f32 tensor, with a 16-lane exponential; rows split
/// over the pool when there are enough of them. tract's x86 softmax is scalar (its fast
/// row kernel exists for arm64 and wasm only): 0.7–0.9 ms of the temporal model here.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SoftmaxOp {
    shape: TVec<usize>,
    pool: Pool,
}

impl Op for SoftmaxOp {
    fn name(&self) -> StaticName {
        "MonoLiftSoftmax".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("over the last axis of {:?}", self.shape)])
    }

    op_as_typed_op!();
}

/// e^x for 16 lanes: x = n·ln 2 + r, e^r by Cephes' degree-6 polynomial (|r| ≤ ln 2 / 2),
/// 2^n by `scalef`. Within 2 ulp over the clamp range; a NaN lane stays NaN (the clamps
/// keep their second operand when either is NaN).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn exp16(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let x = _mm512_min_ps(_mm512_set1_ps(88.376_26), x);
    let x = _mm512_max_ps(_mm512_set1_ps(-87.336_55), x);
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
        _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
    );
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_359_4), x);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.121_944_4e-4), r);
    let mut p = _mm512_set1_ps(1.987_569_1e-4);
    for c in [
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        0.166_666_65,
        0.5,
    ] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let p = _mm512_fmadd_ps(
        _mm512_mul_ps(p, r),
        r,
        _mm512_add_ps(r, _mm512_set1_ps(1.0)),
    );
    _mm512_scalef_ps(p, n)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn softmax_row(x: &[f32], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let mask = |n: usize| -> __mmask16 {
        if n >= 16 {
            0xffff
        } else {
            ((1u32 << n) - 1) as u16
        }
    };
    let len = x.len();
    // SAFETY: every access is masked to the row's `len` values.
    unsafe {
        let mut mx = _mm512_set1_ps(f32::NEG_INFINITY);
        let mut nan = false;
        for i in (0..len).step_by(16) {
            let m = mask(len - i);
            let v = _mm512_mask_loadu_ps(_mm512_set1_ps(f32::NEG_INFINITY), m, x.as_ptr().add(i));
            nan |= _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(v, v) != 0;
            mx = _mm512_max_ps(mx, v);
        }
        let max = if nan {
            f32::NAN
        } else {
            _mm512_reduce_max_ps(mx)
        };
        let (mv, mut sum) = (_mm512_set1_ps(max), _mm512_setzero_ps());
        for i in (0..len).step_by(16) {
            let m = mask(len - i);
            let e = exp16(_mm512_sub_ps(
                _mm512_maskz_loadu_ps(m, x.as_ptr().add(i)),
                mv,
            ));
            sum = _mm512_mask_add_ps(sum, m, sum, e);
            _mm512_mask_storeu_ps(out.as_mut_ptr().add(i), m, e);
        }
        let inv = _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(sum));
        for i in (0..len).step_by(16) {
            let m = mask(len - i);
            let p = out.as_mut_ptr().add(i);
            _mm512_mask_storeu_ps(p, m, _mm512_mul_ps(_mm512_maskz_loadu_ps(m, p), inv));
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn softmax_row(_: &[f32], _: &mut [f32]) {
    unreachable!("the passes run only where supported() is true")
}

impl EvalOp for SoftmaxOp {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let x = inputs[0].try_as_plain_ram()?.as_slice::<f32>()?;
        let len = *self.shape.last().unwrap_or(&1);
        ensure!(
            len > 0 && x.len() % len == 0,
            "MonoLiftSoftmax: input of {} values",
            x.len()
        );
        let rows = x.len() / len;
        // SAFETY: every row is written below.
        let mut out = unsafe { TTensor::uninitialized::<f32>(&self.shape)? };
        let ptr = OutPtr(
            out.try_as_plain_ram_mut()?
                .as_slice_mut::<f32>()?
                .as_mut_ptr(),
        );
        let ptr = &ptr;
        let part = |_: usize, range: std::ops::Range<usize>| {
            for r in range {
                // SAFETY: row r of the output is this share's alone; AVX-512F checked.
                unsafe {
                    let o = std::slice::from_raw_parts_mut(ptr.0.add(r * len), len);
                    softmax_row(&x[r * len..(r + 1) * len], o);
                }
            }
        };
        // A few hundred values are not worth waking the second core for.
        if x.len() < 4096 {
            part(0, 0..rows);
        } else {
            self.pool.each(rows, &part);
        }
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for SoftmaxOp {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type());
        Ok(tvec!(f32::fact(&*self.shape)))
    }

    as_op!();
}

/// Replaces every f32 softmax over the last axis of a concrete shape; returns how many.
pub fn replace_softmaxes(model: &mut TypedModel, threads: usize, _cpu: Avx512) -> TractResult<usize> {
    use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};
    replace_each(model, |model, node| {
        let Some(sm) = node.op_as::<Softmax>() else {
            return Ok(None);
        };
        let fact = model.outlet_fact(node.inputs[0])?;
        let Some(shape) = fact.shape.as_concrete() else {
            return Ok(None);
        };
        if sm.kind != SoftmaxKind::Softmax
            || sm.quant_output_dt.is_some()
            || fact.datum_type != f32::datum_type()
            || shape.is_empty()
            || sm.axes.as_slice() != [shape.len() - 1]
        {
            return Ok(None);
        }
        Ok(Some(SoftmaxOp {
            shape: shape.into(),
            pool: Pool::new(threads),
        }))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::cnn::{PaddingSpec, PoolSpec};

    use crate::backend::conv::supported;
    use crate::backend::conv::tests::values;

    /// Runs `model` once lowered by tract alone and once with our passes (`threads`), on
    /// the same input; returns (how many ops ours replaced, max |difference|).
    fn ours_vs_tract(model: TypedModel, input: TTensor, threads: usize) -> (usize, f32) {
        let cpu = Avx512::detect().expect("callers skip on a CPU without AVX-512F");
        let run = |m: TypedModel| -> Vec<f32> {
            let out = m
                .into_runnable()
                .unwrap()
                .run(tvec!(input.clone().into_tvalue()))
                .unwrap();
            out.iter()
                .flat_map(|o| {
                    o.try_as_plain_ram()
                        .unwrap()
                        .as_slice::<f32>()
                        .unwrap()
                        .to_vec()
                })
                .collect()
        };
        let want = run(model.clone().into_optimized().unwrap());
        let mut ours = model.into_decluttered().unwrap();
        let n = replace_convolutions(&mut ours, threads, cpu).unwrap()
            + replace_linears(&mut ours, threads, cpu).unwrap()
            + replace_mean_var(&mut ours, threads, cpu).unwrap()
            + replace_max_pools(&mut ours, threads, cpu).unwrap()
            + replace_softmaxes(&mut ours, threads, cpu).unwrap();
        ours.optimize().unwrap();
        let got = run(ours);
        assert_eq!(want.len(), got.len());
        (
            n,
            want.iter()
                .zip(&got)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max),
        )
    }

    fn conv_model(
        shape: [usize; 4],
        c_out: usize,
        k: [usize; 2],
        strides: [usize; 2],
        padding: PaddingSpec,
    ) -> TypedModel {
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact(shape)).unwrap();
        let w = TTensor::from_shape(
            &[c_out, shape[1], k[0], k[1]],
            &values(c_out * shape[1] * k[0] * k[1], 7),
        )
        .unwrap();
        let w = m.add_const("w", w).unwrap();
        let b = m
            .add_const(
                "b",
                TTensor::from_shape(&[c_out], &values(c_out, 8)).unwrap(),
            )
            .unwrap();
        let spec = PoolSpec {
            data_format: DataFormat::NCHW,
            kernel_shape: k.iter().copied().collect(),
            padding,
            dilations: None,
            strides: Some(strides.iter().copied().collect()),
            input_channels: shape[1],
            output_channels: c_out,
        };
        let y = m
            .wire_node(
                "conv",
                Conv::new(spec, KernelFormat::OIHW, 1, None),
                &[x, w, b],
            )
            .unwrap();
        m.select_output_outlets(&y).unwrap();
        m
    }

    #[test]
    fn convolutions_match_tracts_own_for_each_padding_and_stride() {
        if !supported() {
            eprintln!("skipped: no AVX-512F on this CPU");
            return;
        }
        let cases = [
            (
                [1, 3, 20, 20],
                16,
                [7, 7],
                [2, 2],
                PaddingSpec::Explicit(tvec![3, 3], tvec![3, 3]),
            ),
            ([1, 8, 9, 9], 12, [3, 3], [1, 1], PaddingSpec::SameUpper),
            ([1, 8, 10, 10], 9, [3, 3], [2, 2], PaddingSpec::SameLower),
            ([1, 5, 7, 11], 10, [3, 2], [1, 2], PaddingSpec::Valid),
            (
                [1, 4, 8, 8],
                8,
                [3, 3],
                [1, 1],
                PaddingSpec::Explicit(tvec![0, 2], tvec![2, 1]),
            ),
            (
                [3, 6, 8, 8],
                16,
                [3, 3],
                [1, 1],
                PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]),
            ),
        ];
        for (shape, c_out, k, s, pad) in cases {
            let input = TTensor::from_shape(&shape, &values(shape.iter().product(), 9)).unwrap();
            for threads in [1, 2] {
                let (n, diff) = ours_vs_tract(
                    conv_model(shape, c_out, k, s, pad.clone()),
                    input.clone(),
                    threads,
                );
                assert_eq!(
                    n, 1,
                    "{shape:?} {k:?} {pad:?}: the convolution was not replaced"
                );
                assert!(
                    diff < 1e-4,
                    "{shape:?} {k:?} {s:?} {pad:?} with {threads} thread(s): max |diff| {diff}"
                );
            }
        }
    }

    #[test]
    fn a_grouped_convolution_stays_tracts() {
        let Some(cpu) = Avx512::detect() else { return };
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact([1, 4, 8, 8])).unwrap();
        let w = m
            .add_const(
                "w",
                TTensor::from_shape(&[4, 2, 3, 3], &values(72, 1)).unwrap(),
            )
            .unwrap();
        let b = m
            .add_const("b", TTensor::from_shape(&[4], &values(4, 2)).unwrap())
            .unwrap();
        let spec = PoolSpec {
            data_format: DataFormat::NCHW,
            kernel_shape: tvec![3, 3],
            padding: PaddingSpec::SameUpper,
            dilations: None,
            strides: None,
            input_channels: 4,
            output_channels: 4,
        };
        let y = m
            .wire_node(
                "conv",
                Conv::new(spec, KernelFormat::OIHW, 2, None),
                &[x, w, b],
            )
            .unwrap();
        m.select_output_outlets(&y).unwrap();
        let mut m = m.into_decluttered().unwrap();
        assert_eq!(replace_convolutions(&mut m, 1, cpu).unwrap(), 0);
    }

    fn linear_model(x_shape: &[usize], expr: &str, w_shape: &[usize]) -> TypedModel {
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact(x_shape)).unwrap();
        let w = TTensor::from_shape(w_shape, &values(w_shape.iter().product(), 3)).unwrap();
        let w = m.add_const("w", w).unwrap();
        let op = EinSum::new(expr.parse().unwrap(), f32::datum_type());
        let y = m.wire_node("mm", op, &[x, w]).unwrap();
        m.select_output_outlets(&y).unwrap();
        m
    }

    #[test]
    fn large_products_with_constant_weights_match_tracts_own() {
        let Some(cpu) = Avx512::detect() else { return };
        if !supported() {
            eprintln!("skipped: no AVX-512F on this CPU");
            return;
        }
        // The temporal model's K/V projection, the same without the unit axis, a few-token
        // projection, and the attention output projection (heads × head size contracted
        // against a 3-D weight).
        let cases: [(&[usize], &str, &[usize]); 4] = [
            (&[1, 257, 256], "amk,kn->mn", &[256, 256]),
            (&[257, 256], "mk,kn->amn", &[256, 256]),
            (&[1, 9, 256], "amk,kn->mn", &[256, 1024]),
            (&[9, 8, 32], "mbk,bkn->amn", &[8, 32, 256]),
        ];
        for (xs, expr, ws) in cases {
            let input = TTensor::from_shape(xs, &values(xs.iter().product(), 4)).unwrap();
            for threads in [1, 2] {
                let (n, diff) = ours_vs_tract(linear_model(xs, expr, ws), input.clone(), threads);
                assert_eq!(n, 1, "{expr}: not replaced");
                assert!(
                    diff < 1e-4,
                    "{expr} with {threads} thread(s): max |diff| {diff}"
                );
            }
        }
        // A projection with its bias: the Add is folded into the product.
        let mut m = linear_model(&[1, 9, 256], "amk,kn->mn", &[256, 1024]);
        let y = m.outputs[0];
        let b = m
            .add_const(
                "bias",
                TTensor::from_shape(&[1, 1024], &values(1024, 8)).unwrap(),
            )
            .unwrap();
        let z = m
            .wire_node(
                "bias_add",
                tract_onnx::tract_core::ops::math::add(),
                &[y, b],
            )
            .unwrap();
        m.select_output_outlets(&z).unwrap();
        let input = TTensor::from_shape(&[1, 9, 256], &values(9 * 256, 4)).unwrap();
        for threads in [1, 2] {
            let (n, diff) = ours_vs_tract(m.clone(), input.clone(), threads);
            assert_eq!(n, 1);
            assert!(
                diff < 1e-4,
                "with bias, {threads} thread(s): max |diff| {diff}"
            );
        }
        let mut fused = m.into_decluttered().unwrap();
        replace_linears(&mut fused, 1, cpu).unwrap();
        let fused = fused.into_compact().unwrap();
        assert!(
            fused.nodes.iter().all(|n| n.op.name() != "Add"),
            "the bias Add is still there"
        );
        // Too small to be worth a dispatch: left to tract.
        let mut m = linear_model(&[1, 4, 64], "amk,kn->mn", &[64, 64])
            .into_decluttered()
            .unwrap();
        assert_eq!(replace_linears(&mut m, 1, cpu).unwrap(), 0);
        // The contracted axes of x in another order than w's: not a plain x · w.
        let mut m = linear_model(&[9, 8, 32], "mbk,kbn->mn", &[32, 8, 1024])
            .into_decluttered()
            .unwrap();
        assert_eq!(replace_linears(&mut m, 1, cpu).unwrap(), 0);
        // A transposed weight (`nk`) is not `x · w`: left to tract.
        let mut m = linear_model(&[257, 256], "mk,nk->mn", &[256, 256])
            .into_decluttered()
            .unwrap();
        assert_eq!(replace_linears(&mut m, 1, cpu).unwrap(), 0);
    }

    #[test]
    fn groupnorm_statistics_match_tracts_own() {
        let Some(cpu) = Avx512::detect() else { return };
        if !supported() {
            eprintln!("skipped: no AVX-512F on this CPU");
            return;
        }
        use tract_onnx::tract_core::ops::math::sub;
        use tract_onnx::tract_core::ops::nn::{Reduce, Reducer};
        // A GroupNorm's statistics: 8 groups of 64 channels × 5 × 7 (a 16-lane tail).
        let shape = [1usize, 8, 64 * 35];
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact(shape)).unwrap();
        let mean = m
            .wire_node("mean", Reduce::new(tvec![2], Reducer::Mean), &[x])
            .unwrap();
        let centred = m.wire_node("centred", sub(), &[x, mean[0]]).unwrap();
        let var = m
            .wire_node(
                "var",
                Reduce::new(tvec![2], Reducer::MeanOfSquares),
                &centred,
            )
            .unwrap();
        m.select_output_outlets(&[mean[0], var[0]]).unwrap();
        // Offset values: a one-pass E[x²] − E[x]² would lose digits here, two passes do not.
        let v: Vec<f32> = values(shape.iter().product(), 5)
            .iter()
            .map(|v| 100.0 + v)
            .collect();
        let input = TTensor::from_shape(&shape, &v).unwrap();
        // Against a float64 reference (the two f32 summation orders differ by a few ulp of
        // the sums, 2e-4 on a mean of 100 between ours and tract's).
        let mut want = vec![];
        let len = shape[2];
        for row in v.chunks(len) {
            let mean = row.iter().map(|&x| x as f64).sum::<f64>() / len as f64;
            let var = row.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / len as f64;
            want.push((mean, var));
        }
        for threads in [1, 2] {
            let mut ours = m.clone().into_decluttered().unwrap();
            assert_eq!(replace_mean_var(&mut ours, threads, cpu).unwrap(), 1);
            let plan = ours.into_optimized().unwrap().into_runnable().unwrap();
            let out = plan.run(tvec!(input.clone().into_tvalue())).unwrap();
            let got: Vec<Vec<f32>> = out
                .iter()
                .map(|o| {
                    o.try_as_plain_ram()
                        .unwrap()
                        .as_slice::<f32>()
                        .unwrap()
                        .to_vec()
                })
                .collect();
            for (r, (mean, var)) in want.iter().enumerate() {
                assert!(
                    (got[0][r] as f64 - mean).abs() <= 1e-6 * mean.abs(),
                    "row {r} mean {} vs {mean}",
                    got[0][r]
                );
                assert!(
                    (got[1][r] as f64 - var).abs() <= 1e-4 * var,
                    "row {r} var {} vs {var}",
                    got[1][r]
                );
            }
        }
        let (n, diff) = ours_vs_tract(m, input, 2);
        assert_eq!(n, 1);
        assert!(diff < 1e-3, "ours vs tract's: max |diff| {diff}");
    }

    fn max_pool_model(shape: [usize; 4], k: usize, s: usize, padding: PaddingSpec) -> TypedModel {
        use tract_onnx::tract_core::ops::cnn::MaxPool;
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact(shape)).unwrap();
        let spec = PoolSpec {
            data_format: DataFormat::NCHW,
            kernel_shape: tvec![k, k],
            padding,
            dilations: None,
            strides: Some(tvec![s, s]),
            input_channels: shape[1],
            output_channels: shape[1],
        };
        let y = m
            .wire_node(
                "pool",
                MaxPool {
                    pool_spec: spec,
                    with_index_outputs: None,
                },
                &[x],
            )
            .unwrap();
        m.select_output_outlets(&y).unwrap();
        m
    }

    #[test]
    fn max_pooling_matches_tracts_own_and_keeps_a_nan() {
        let Some(cpu) = Avx512::detect() else { return };
        if !supported() {
            eprintln!("skipped: no AVX-512F on this CPU");
            return;
        }
        let cases = [
            (
                [1, 4, 16, 16],
                3,
                2,
                PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]),
            ),
            ([2, 3, 9, 7], 3, 2, PaddingSpec::SameUpper),
            ([1, 2, 8, 8], 2, 2, PaddingSpec::Valid),
            (
                [1, 2, 7, 7],
                3,
                1,
                PaddingSpec::Explicit(tvec![0, 2], tvec![2, 0]),
            ),
        ];
        for (shape, k, s, pad) in cases {
            let input = TTensor::from_shape(&shape, &values(shape.iter().product(), 6)).unwrap();
            for threads in [1, 2] {
                let (n, diff) = ours_vs_tract(
                    max_pool_model(shape, k, s, pad.clone()),
                    input.clone(),
                    threads,
                );
                assert_eq!(n, 1, "{shape:?} {pad:?}: not replaced");
                assert_eq!(
                    diff, 0.0,
                    "{shape:?} {k} {s} {pad:?} with {threads} thread(s)"
                );
            }
        }
        let mut m = max_pool_model([1, 1, 4, 4], 2, 2, PaddingSpec::Valid)
            .into_decluttered()
            .unwrap();
        assert_eq!(replace_max_pools(&mut m, 1, cpu).unwrap(), 1);
        let mut x = vec![0f32; 16];
        x[5] = f32::NAN;
        let plan = m.into_optimized().unwrap().into_runnable().unwrap();
        let out = plan
            .run(tvec!(TTensor::from_shape(&[1, 1, 4, 4], &x)
                .unwrap()
                .into_tvalue()))
            .unwrap();
        let y = out[0]
            .try_as_plain_ram()
            .unwrap()
            .as_slice::<f32>()
            .unwrap()
            .to_vec();
        assert!(y[0].is_nan() && y[1..].iter().all(|v| *v == 0.0), "{y:?}");
    }

    #[test]
    fn softmax_matches_tracts_own_and_a_nan_row_stays_nan() {
        if !supported() {
            eprintln!("skipped: no AVX-512F on this CPU");
            return;
        }
        use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};
        // The cross-attention scores (8 heads × 9 queries × 257 keys), the self-attention
        // ones (9 keys), and wide logits with a large spread.
        for (shape, scale) in [
            (vec![8, 9, 257], 4.0),
            (vec![8, 9, 9], 4.0),
            (vec![3, 1000], 60.0),
        ] {
            let mut m = TypedModel::default();
            let x = m.add_source("x", f32::fact(&shape)).unwrap();
            let op = Softmax {
                axes: tvec![shape.len() - 1],
                quant_output_dt: None,
                kind: SoftmaxKind::Softmax,
            };
            let y = m.wire_node("softmax", op, &[x]).unwrap();
            m.select_output_outlets(&y).unwrap();
            let v: Vec<f32> = values(shape.iter().product(), 11)
                .iter()
                .map(|v| v * scale)
                .collect();
            let input = TTensor::from_shape(&shape, &v).unwrap();
            for threads in [1, 2] {
                let (n, diff) = ours_vs_tract(m.clone(), input.clone(), threads);
                assert_eq!(n, 1, "{shape:?}: not replaced");
                assert!(
                    diff < 2e-6,
                    "{shape:?} with {threads} thread(s): max |diff| {diff}"
                );
            }
        }
        let mut out = vec![0f32; 20];
        let mut x: Vec<f32> = (0..20).map(|i| i as f32).collect();
        // SAFETY: supported() checked above.
        unsafe { softmax_row(&x, &mut out) };
        assert!((out.iter().sum::<f32>() - 1.0).abs() < 1e-6 && out[19] > out[18]);
        x[17] = f32::NAN;
        unsafe { softmax_row(&x, &mut out) };
        assert!(out.iter().all(|v| v.is_nan()), "{out:?}");
    }
}
