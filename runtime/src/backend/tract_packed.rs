//! The packed AVX-512 kernels of [`super::conv`] as tract ops, and the passes that put them
//! in place of tract's `Conv` and of its large constant-weight `EinSum`s before tract
//! lowers the model. Both run on the process's [`SpinPool`] for the backend's thread count.
//!
//! The passes run on the decluttered model, so a convolution already carries whatever
//! tract folded into it (a preceding `Pad`, a following per-channel scale or bias), and
//! they only take what they run exactly: f32, group 1, NCHW, two spatial
//! axes, OIHW constant weights, a constant bias, concrete shapes; products `x · w` with a
//! constant `w` (any rank, its contracted axes first) of at least [`MIN_LINEAR_MACS`]
//! multiply-adds (all of the temporal model's projections). Anything else stays tract's.
//! `MONOLIFT_TRACT_KERNELS=tract` keeps every op tract's own (for A/B runs), as does a CPU
//! without AVX-512F.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use tract_onnx::prelude::{Tensor as TTensor, *};
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::nn::DataFormat;

use super::conv::{supported, ConvGeometry, PackedConv, PackedLinear};
use super::pool::{shared_pool, SpinPool};

/// Per-model scratch: the padded input and one column buffer per thread.
#[derive(Debug, Default)]
struct Scratch {
    padded: Vec<f32>,
    /// One per pool thread; the mutex only hands each thread its own buffer.
    columns: Vec<Mutex<Vec<f32>>>,
}

#[derive(Debug, Clone)]
pub struct PackedConvOp {
    conv: Arc<PackedConv>,
    /// Images in the batch, each convolved in turn.
    batch: usize,
    scratch: Arc<Mutex<Scratch>>,
    pool: Arc<SpinPool>,
}

impl PartialEq for PackedConvOp {
    fn eq(&self, other: &Self) -> bool {
        self.conv == other.conv && self.batch == other.batch
    }
}
impl Eq for PackedConvOp {}

/// The output pointer, shared by the threads that write disjoint panels of it.
struct OutPtr(*mut f32);
// SAFETY: every thread writes only the columns of its own panels (`PackedConv::panels_of`).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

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
        let mut guard = self.scratch.lock().unwrap_or_else(|p| p.into_inner());
        let Scratch { padded, columns } = &mut *guard;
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
            self.pool.run(&|t| {
                let mut cols = columns[t].lock().unwrap_or_else(|p| p.into_inner());
                // SAFETY: panels_of splits the panels disjointly; the pass checked AVX-512F.
                unsafe { conv.run_panels(padded, conv.panels_of(t, threads), &mut cols, ptr.0) };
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

/// Whether the pass is on: AVX-512F present and not turned off by `MONOLIFT_TRACT_KERNELS=tract`.
pub fn enabled() -> bool {
    supported()
        && std::env::var("MONOLIFT_TRACT_KERNELS")
            .map(|v| v != "tract")
            .unwrap_or(true)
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
        pool: shared_pool(threads),
    }))
}

/// Replaces every convolution [`packed_for`] accepts, to run on `threads` threads of the
/// process's [`shared_pool`]; returns how many it replaced.
pub fn replace_convolutions(model: &mut TypedModel, threads: usize) -> TractResult<usize> {
    let mut replaced = 0;
    for id in model.eval_order()? {
        let node = &model.nodes[id];
        let Some(op) = packed_for(model, node, threads)? else {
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
#[derive(Debug, Clone)]
pub struct PackedLinearOp {
    lin: Arc<PackedLinear>,
    out_shape: TVec<usize>,
    pool: Arc<SpinPool>,
}

impl PartialEq for PackedLinearOp {
    fn eq(&self, other: &Self) -> bool {
        self.lin == other.lin && self.out_shape == other.out_shape
    }
}
impl Eq for PackedLinearOp {}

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
        let (threads, ptr) = (self.pool.threads(), &ptr);
        self.pool.run(&|t| {
            // SAFETY: tiles_of splits the tiles disjointly; the pass checked AVX-512F.
            unsafe { lin.run_tiles(x, lin.tiles_of(t, threads), ptr.0) };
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
        let (i0, i1, o) = (axis.inputs[0].as_slice(), axis.inputs[1].as_slice(), axis.outputs[0].as_slice());
        let dim = i0.first().map(|&p| xs[p]).or(i1.first().map(|&p| ws[p])).or(o.first().map(|&p| os[p]));
        match (i0, i1, o) {
            (&[x], &[], &[y]) => ms.push((x, y)),
            (&[x], &[v], &[]) => ks.push((x, v)),
            (&[], &[v], &[y]) => ns.push((v, y)),
            (_, &[], _) if dim == Some(1) && i0.len() <= 1 && o.len() <= 1 => {}
            _ => return Ok(None),
        }
    }
    let dims = |shape: &[usize], at: &mut dyn Iterator<Item = usize>| at.map(|p| shape[p]).product::<usize>();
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
        let mut v: Vec<(usize, usize)> = pairs.iter().copied().filter(|a| shape[a.0] != 1).collect();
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
        pool: shared_pool(threads),
    }))
}

/// Replaces every large constant-weight product [`linear_for`] accepts; returns how many.
pub fn replace_linears(model: &mut TypedModel, threads: usize) -> TractResult<usize> {
    let mut replaced = 0;
    for id in model.eval_order()? {
        let node = &model.nodes[id];
        let Some(op) = linear_for(model, node, threads)? else {
            continue;
        };
        let patch = TypedModelPatch::replace_single_op(model, node, &node.inputs[..1], op)?;
        patch.apply(model)?;
        replaced += 1;
    }
    REPLACED.fetch_add(replaced, Ordering::Relaxed);
    Ok(replaced)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::cnn::{PaddingSpec, PoolSpec};

    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9e3779b97f4a7c15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// Runs `model` once lowered by tract alone and once with our passes (`threads`), on
    /// the same input; returns (how many ops ours replaced, max |difference|).
    fn ours_vs_tract(model: TypedModel, input: TTensor, threads: usize) -> (usize, f32) {
        let run = |m: TypedModel| -> Vec<f32> {
            let out = m
                .into_runnable()
                .unwrap()
                .run(tvec!(input.clone().into_tvalue()))
                .unwrap();
            out[0]
                .try_as_plain_ram()
                .unwrap()
                .as_slice::<f32>()
                .unwrap()
                .to_vec()
        };
        let want = run(model.clone().into_optimized().unwrap());
        let mut ours = model.into_decluttered().unwrap();
        let n = replace_convolutions(&mut ours, threads).unwrap()
            + replace_linears(&mut ours, threads).unwrap();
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
        assert_eq!(replace_convolutions(&mut m, 1).unwrap(), 0);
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
                assert!(diff < 1e-4, "{expr} with {threads} thread(s): max |diff| {diff}");
            }
        }
        // Too small to be worth a dispatch: left to tract.
        let mut m = linear_model(&[1, 4, 64], "amk,kn->mn", &[64, 64]).into_decluttered().unwrap();
        assert_eq!(replace_linears(&mut m, 1).unwrap(), 0);
        // The contracted axes of x in another order than w's: not a plain x · w.
        let mut m = linear_model(&[9, 8, 32], "mbk,kbn->mn", &[32, 8, 1024]).into_decluttered().unwrap();
        assert_eq!(replace_linears(&mut m, 1).unwrap(), 0);
        // A transposed weight (`nk`) is not `x · w`: left to tract.
        let mut m = linear_model(&[257, 256], "mk,nk->mn", &[256, 256])
            .into_decluttered()
            .unwrap();
        assert_eq!(replace_linears(&mut m, 1).unwrap(), 0);
    }
}
