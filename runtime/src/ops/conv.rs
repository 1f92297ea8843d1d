//! [`PackedConvOp`]: a convolution on the packed kernel ([`super::kernels::PackedConv`]), and
//! the pass that puts it in place of tract's `Conv` where it runs it exactly.

use std::sync::{Arc, Mutex};

use tract_onnx::prelude::{Tensor as TTensor, *};
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::nn::DataFormat;

use super::kernels::{Avx512, Avx512Bf16, ConvGeometry, PackedConv};
use super::{replace_each, Buffers, OutPtr, Pool, Scratch};

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PackedConvOp {
    conv: Arc<PackedConv>,
    /// Images in the batch, each convolved in turn.
    batch: usize,
    scratch: Scratch,
    pool: Pool,
}

impl Op for PackedConvOp {
    fn name(&self) -> StaticName {
        "MonoLiftPackedConv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let g = &self.conv.geo;
        Ok(vec![format!(
            "{}→{} {}×{} stride {:?} pad {:?} on {}×{} → {}×{} (m {} k {} n {}){}",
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
            g.n(),
            if self.conv.is_bf16() { ", bf16 products" } else { "" }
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
        let mut out = unsafe { TTensor::uninitialized::<f32>(&[self.batch, g.c_out, g.h_out, g.w_out])? };
        let base = out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr();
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

/// The op for one node, or `None` where the convolution is outside what it runs exactly.
fn packed_for(
    model: &TypedModel,
    node: &TypedNode,
    threads: usize,
    bf16: Option<Avx512Bf16>,
) -> TractResult<Option<PackedConvOp>> {
    let Some(op) = node.op_as::<Conv>() else {
        return Ok(None);
    };
    if op.q_params.is_some() || op.group != 1 || op.kernel_fmt != KernelFormat::OIHW || node.inputs.len() != 3 {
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
        || w.shape() != [ps.output_channels, c_in, ps.kernel_shape[0], ps.kernel_shape[1]]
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
    let conv = match bf16 {
        Some(cpu) => conv.with_bf16(cpu),
        None => conv,
    };
    Ok(Some(PackedConvOp {
        conv: Arc::new(conv),
        batch: shape[0],
        scratch: Default::default(),
        pool: Pool::new(threads),
    }))
}

/// Replaces every convolution [`packed_for`] accepts, to run on `threads` threads of the
/// process's [`shared_pool`] (with bf16 products if `bf16`); returns how many it replaced.
pub fn replace_convolutions(
    model: &mut TypedModel,
    threads: usize,
    _cpu: Avx512,
    bf16: Option<Avx512Bf16>,
) -> TractResult<usize> {
    replace_each(model, |m, node| packed_for(m, node, threads, bf16))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::cnn::{PaddingSpec, PoolSpec};

    use crate::ops::kernels::supported;
    use crate::ops::kernels::tests::values;
    use crate::ops::testing::ours_vs_tract;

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
            .add_const("b", TTensor::from_shape(&[c_out], &values(c_out, 8)).unwrap())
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
            .wire_node("conv", Conv::new(spec, KernelFormat::OIHW, 1, None), &[x, w, b])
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
                let (n, diff) = ours_vs_tract(conv_model(shape, c_out, k, s, pad.clone()), input.clone(), threads);
                assert_eq!(n, 1, "{shape:?} {k:?} {pad:?}: the convolution was not replaced");
                assert!(
                    diff < 1e-4,
                    "{shape:?} {k:?} {s:?} {pad:?} with {threads} thread(s): max |diff| {diff}"
                );
            }
        }
    }

    #[test]
    fn bf16_convolutions_stay_within_bf16_rounding_of_tracts_f32() {
        let Some(bf16) = crate::ops::kernels::Avx512Bf16::detect() else {
            eprintln!("skipped: no AVX-512-BF16 on this CPU");
            return;
        };
        let (shape, c_out) = ([2, 16, 12, 12], 24);
        let pad = PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]);
        let input = TTensor::from_shape(&shape, &values(shape.iter().product(), 9)).unwrap();
        for threads in [1, 2] {
            let m = conv_model(shape, c_out, [3, 3], [1, 1], pad.clone());
            let (n, diff) = crate::ops::testing::ours_vs_tract_with(m, input.clone(), threads, Some(bf16));
            assert_eq!(n, 1);
            // k = 144 products of values in [-1, 1], each rounded to 8 significant bits: off
            // by more than f32 sums are, by less than the rounding's bound
            let bound = 4.0 * 144f32.sqrt() / 512.0;
            assert!(
                diff > 1e-4 && diff < bound,
                "{threads} thread(s): max |diff| {diff} (bound {bound})"
            );
        }
    }

    #[test]
    fn a_grouped_convolution_stays_tracts() {
        let Some(cpu) = Avx512::detect() else { return };
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact([1, 4, 8, 8])).unwrap();
        let w = m
            .add_const("w", TTensor::from_shape(&[4, 2, 3, 3], &values(72, 1)).unwrap())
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
            .wire_node("conv", Conv::new(spec, KernelFormat::OIHW, 2, None), &[x, w, b])
            .unwrap();
        m.select_output_outlets(&y).unwrap();
        let mut m = m.into_decluttered().unwrap();
        assert_eq!(replace_convolutions(&mut m, 1, cpu, None).unwrap(), 0);
    }
}
