//! [`MeanVarOp`]: GroupNorm's statistics in one two-pass op, and the pass that finds them.

use std::sync::atomic::Ordering;

use tract_onnx::prelude::{Tensor as TTensor, *};
use tract_onnx::tract_core::internal::*;

use super::kernels::Avx512;
use super::{OutPtr, Pool, REPLACED};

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
    let tail: f32 = chunks.remainder().iter().map(|v| (v - mean) * (v - mean)).sum();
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
        let pm = OutPtr(mean.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr());
        let pv = OutPtr(var.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr());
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
    let last_axis_reduce = |node: &TypedNode, reducer: Reducer, model: &TypedModel| -> Option<TVec<usize>> {
        let r = node.op_as::<Reduce>()?;
        let fact = model.outlet_fact(node.inputs[0]).ok()?;
        let shape = fact.shape.as_concrete()?;
        (r.reducer == reducer && fact.datum_type == f32::datum_type() && r.axes.as_slice() == [shape.len() - 1])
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
        let found = model.outlet_successors(OutletId::new(id, 0)).iter().find_map(|s| {
            let sub = &model.nodes[s.node];
            let ok = sub.op.name() == "Sub" && sub.inputs.as_slice() == [x, OutletId::new(id, 0)];
            let succ = model.outlet_successors(OutletId::new(sub.id, 0));
            (ok && succ.len() == 1).then(|| succ[0].node)
        });
        let Some(sq) = found else { continue };
        if last_axis_reduce(&model.nodes[sq], Reducer::MeanOfSquares, model).as_ref() != Some(&shape) {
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

#[cfg(test)]
mod tests {
    use super::*;

    use crate::ops::kernels::supported;
    use crate::ops::kernels::tests::values;
    use crate::ops::testing::ours_vs_tract;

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
        let mean = m.wire_node("mean", Reduce::new(tvec![2], Reducer::Mean), &[x]).unwrap();
        let centred = m.wire_node("centred", sub(), &[x, mean[0]]).unwrap();
        let var = m
            .wire_node("var", Reduce::new(tvec![2], Reducer::MeanOfSquares), &centred)
            .unwrap();
        m.select_output_outlets(&[mean[0], var[0]]).unwrap();
        // Offset values: a one-pass E[x²] − E[x]² would lose digits here, two passes do not.
        let v: Vec<f32> = values(shape.iter().product(), 5).iter().map(|v| 100.0 + v).collect();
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
                .map(|o| o.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().to_vec())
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
}
