//! [`PackedLinearOp`]: a product with constant weights on the packed kernel
//! ([`super::kernels::PackedLinear`]), the pass that puts it in place of tract's large
//! constant-weight `EinSum`s, and the folding of the bias `Add` after it.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use tract_onnx::prelude::{Tensor as TTensor, *};
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::einsum::EinSum;

use super::kernels::{Avx512, Avx512Bf16, PackedLinear};
use super::{OutPtr, Pool, REPLACED};

/// A product with a constant right-hand side, `x (m × k) · w (k × n)`, on the pool.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PackedLinearOp {
    lin: Arc<PackedLinear>,
    out_shape: TVec<usize>,
    pool: Pool,
    /// With bf16 products: the token, and the input's bf16 pairs (kept between steps).
    bf16: Option<(Avx512Bf16, Pairs)>,
}

/// The input's bf16 pairs, shared by the op's clones; not part of what makes two ops equal.
#[derive(Debug, Default, Clone)]
struct Pairs(Arc<Mutex<Vec<u32>>>);

impl PartialEq for Pairs {
    fn eq(&self, _: &Pairs) -> bool {
        true
    }
}
impl Eq for Pairs {}

impl Op for PackedLinearOp {
    fn name(&self) -> StaticName {
        "MonoLiftPackedLinear".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "m {} k {} n {} → {:?}{}",
            self.lin.m,
            self.lin.k,
            self.lin.n,
            self.out_shape,
            if self.bf16.is_some() { ", bf16 products" } else { "" }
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
        let ptr = OutPtr(out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr());
        let ptr = &ptr;
        if let Some((cpu, pairs)) = &self.bf16 {
            let mut x16 = pairs.0.lock().unwrap_or_else(|p| p.into_inner());
            x16.resize(lin.pairs_len(), 0);
            lin.pairs_of(*cpu, x, &mut x16);
            let x16 = &*x16;
            self.pool.each(lin.m_panels() * lin.n_panels(), &|_, tiles| {
                // SAFETY: the threads' tiles are disjoint; the token proves AVX-512-BF16.
                unsafe { lin.run_tiles_bf16(x16, tiles, ptr.0) };
            });
            return Ok(tvec!(out.into_tvalue()));
        }
        self.pool.each(lin.m_panels() * lin.n_panels(), &|_, tiles| {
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
        Ok(tvec!((Cost::FMA(f32::datum_type()), self.lin.macs().to_dim())))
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
    bf16: Option<Avx512Bf16>,
) -> TractResult<Option<PackedLinearOp>> {
    let Some(op) = node.op_as::<EinSum>() else {
        return Ok(None);
    };
    if op.q_params.is_some() || op.operating_dt != f32::datum_type() || node.inputs.len() != 2 {
        return Ok(None);
    }
    let (xf, wf) = (model.outlet_fact(node.inputs[0])?, model.outlet_fact(node.inputs[1])?);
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
    let lin = match bf16 {
        Some(cpu) => lin.with_bf16(cpu),
        None => lin,
    };
    Ok(Some(PackedLinearOp {
        lin: Arc::new(lin),
        out_shape: os.into(),
        pool: Pool::new(threads),
        bf16: bf16.map(|cpu| (cpu, Pairs::default())),
    }))
}

/// Replaces every large constant-weight product [`linear_for`] accepts (with bf16 products if
/// `bf16`); returns how many.
pub fn replace_linears(
    model: &mut TypedModel,
    threads: usize,
    _cpu: Avx512,
    bf16: Option<Avx512Bf16>,
) -> TractResult<usize> {
    let mut replaced = 0;
    for id in model.eval_order()? {
        let node = &model.nodes[id];
        let Some(mut op) = linear_for(model, node, threads, bf16)? else {
            continue;
        };
        // The bias Add that follows a projection: folded into the product's store.
        let mut last = OutletId::new(id, 0);
        if let Some((add, bias)) = bias_add_after(model, last, op.lin.n, &op.out_shape) {
            let lin = (*op.lin).clone().with_bias(&bias).map_err(|e| format_err!("{e}"))?;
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
fn bias_add_after(model: &TypedModel, outlet: OutletId, n: usize, shape: &[usize]) -> Option<(usize, Vec<f32>)> {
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
    Some((add.id, bias.try_as_plain_ram().ok()?.as_slice::<f32>().ok()?.to_vec()))
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::ops::kernels::supported;
    use crate::ops::kernels::tests::values;
    use crate::ops::testing::ours_vs_tract;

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
                assert!(diff < 1e-4, "{expr} with {threads} thread(s): max |diff| {diff}");
            }
        }
        // With bf16 products (the input's pairs made in the op): off by bf16's rounding only.
        if let Some(bf16) = crate::ops::kernels::Avx512Bf16::detect() {
            for (xs, expr, ws) in cases {
                let input = TTensor::from_shape(xs, &values(xs.iter().product(), 4)).unwrap();
                let k = ws[..ws.len() - 1].iter().product::<usize>() as f32;
                for threads in [1, 2] {
                    let m = linear_model(xs, expr, ws);
                    let (n, diff) = crate::ops::testing::ours_vs_tract_with(m, input.clone(), threads, Some(bf16));
                    assert_eq!(n, 1, "{expr}: not replaced");
                    let bound = 4.0 * k.sqrt() / 512.0;
                    assert!(
                        diff > 1e-4 && diff < bound,
                        "{expr} bf16, {threads} thread(s): {diff} (bound {bound})"
                    );
                }
            }
        }
        // A projection with its bias: the Add is folded into the product.
        let mut m = linear_model(&[1, 9, 256], "amk,kn->mn", &[256, 1024]);
        let y = m.outputs[0];
        let b = m
            .add_const("bias", TTensor::from_shape(&[1, 1024], &values(1024, 8)).unwrap())
            .unwrap();
        let z = m
            .wire_node("bias_add", tract_onnx::tract_core::ops::math::add(), &[y, b])
            .unwrap();
        m.select_output_outlets(&z).unwrap();
        let input = TTensor::from_shape(&[1, 9, 256], &values(9 * 256, 4)).unwrap();
        for threads in [1, 2] {
            let (n, diff) = ours_vs_tract(m.clone(), input.clone(), threads);
            assert_eq!(n, 1);
            assert!(diff < 1e-4, "with bias, {threads} thread(s): max |diff| {diff}");
        }
        let mut fused = m.into_decluttered().unwrap();
        replace_linears(&mut fused, 1, cpu, None).unwrap();
        let fused = fused.into_compact().unwrap();
        assert!(
            fused.nodes.iter().all(|n| n.op.name() != "Add"),
            "the bias Add is still there"
        );
        // Too small to be worth a dispatch: left to tract.
        let mut m = linear_model(&[1, 4, 64], "amk,kn->mn", &[64, 64])
            .into_decluttered()
            .unwrap();
        assert_eq!(replace_linears(&mut m, 1, cpu, None).unwrap(), 0);
        // The contracted axes of x in another order than w's: not a plain x · w.
        let mut m = linear_model(&[9, 8, 32], "mbk,kbn->mn", &[32, 8, 1024])
            .into_decluttered()
            .unwrap();
        assert_eq!(replace_linears(&mut m, 1, cpu, None).unwrap(), 0);
        // A transposed weight (`nk`) is not `x · w`: left to tract.
        let mut m = linear_model(&[257, 256], "mk,nk->mn", &[256, 256])
            .into_decluttered()
            .unwrap();
        assert_eq!(replace_linears(&mut m, 1, cpu, None).unwrap(), 0);
    }
}
