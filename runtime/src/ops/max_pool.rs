//! [`MaxPoolOp`]: 2-D max pooling split over the pool, and its pass.

use tract_onnx::prelude::{Tensor as TTensor, *};
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::nn::DataFormat;

use super::kernels::Avx512;
use super::{replace_each, OutPtr, Pool};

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
                    src[x0..x1].iter().fold(f32::NEG_INFINITY, |m, &v| nan_max(m, v))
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
        ensure!(x.len() == n * c * h * w, "MonoLiftMaxPool: input of {} values", x.len());
        let planes = n * c;
        // SAFETY: every plane is written below.
        let mut out = unsafe { TTensor::uninitialized::<f32>(&[n, c, ho, wo])? };
        let ptr = OutPtr(out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr());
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

fn max_pool_for(model: &TypedModel, node: &TypedNode, threads: usize) -> TractResult<Option<MaxPoolOp>> {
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
                (start.clamp(0, len) as u32, end.max(start.clamp(0, len)) as u32)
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

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::cnn::{PaddingSpec, PoolSpec};

    use crate::ops::kernels::supported;
    use crate::ops::kernels::tests::values;
    use crate::ops::testing::ours_vs_tract;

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
            ([1, 4, 16, 16], 3, 2, PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1])),
            ([2, 3, 9, 7], 3, 2, PaddingSpec::SameUpper),
            ([1, 2, 8, 8], 2, 2, PaddingSpec::Valid),
            ([1, 2, 7, 7], 3, 1, PaddingSpec::Explicit(tvec![0, 2], tvec![2, 0])),
        ];
        for (shape, k, s, pad) in cases {
            let input = TTensor::from_shape(&shape, &values(shape.iter().product(), 6)).unwrap();
            for threads in [1, 2] {
                let (n, diff) = ours_vs_tract(max_pool_model(shape, k, s, pad.clone()), input.clone(), threads);
                assert_eq!(n, 1, "{shape:?} {pad:?}: not replaced");
                assert_eq!(diff, 0.0, "{shape:?} {k} {s} {pad:?} with {threads} thread(s)");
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
            .run(tvec!(TTensor::from_shape(&[1, 1, 4, 4], &x).unwrap().into_tvalue()))
            .unwrap();
        let y = out[0].try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().to_vec();
        assert!(y[0].is_nan() && y[1..].iter().all(|v| *v == 0.0), "{y:?}");
    }
}
