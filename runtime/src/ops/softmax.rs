//! [`SoftmaxOp`]: softmax over the last axis with a 16-lane exponential, and its pass.

use tract_onnx::prelude::{Tensor as TTensor, *};
use tract_onnx::tract_core::internal::*;

use super::kernels::Avx512;
use super::{replace_each, OutPtr, Pool};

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
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(
        x,
        _mm512_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_359_4), x);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.121_944_4e-4), r);
    let mut p = _mm512_set1_ps(1.987_569_1e-4);
    for c in [1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let p = _mm512_fmadd_ps(_mm512_mul_ps(p, r), r, _mm512_add_ps(r, _mm512_set1_ps(1.0)));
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
        let max = if nan { f32::NAN } else { _mm512_reduce_max_ps(mx) };
        let (mv, mut sum) = (_mm512_set1_ps(max), _mm512_setzero_ps());
        for i in (0..len).step_by(16) {
            let m = mask(len - i);
            let e = exp16(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, x.as_ptr().add(i)), mv));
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
        let ptr = OutPtr(out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr());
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

    use crate::ops::kernels::supported;
    use crate::ops::kernels::tests::values;
    use crate::ops::testing::ours_vs_tract;

    #[test]
    fn softmax_matches_tracts_own_and_a_nan_row_stays_nan() {
        if !supported() {
            eprintln!("skipped: no AVX-512F on this CPU");
            return;
        }
        use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};
        // The cross-attention scores (8 heads × 9 queries × 257 keys), the self-attention
        // ones (9 keys), and wide logits with a large spread.
        for (shape, scale) in [(vec![8, 9, 257], 4.0), (vec![8, 9, 9], 4.0), (vec![3, 1000], 60.0)] {
            let mut m = TypedModel::default();
            let x = m.add_source("x", f32::fact(&shape)).unwrap();
            let op = Softmax {
                axes: tvec![shape.len() - 1],
                quant_output_dt: None,
                kind: SoftmaxKind::Softmax,
            };
            let y = m.wire_node("softmax", op, &[x]).unwrap();
            m.select_output_outlets(&y).unwrap();
            let v: Vec<f32> = values(shape.iter().product(), 11).iter().map(|v| v * scale).collect();
            let input = TTensor::from_shape(&shape, &v).unwrap();
            for threads in [1, 2] {
                let (n, diff) = ours_vs_tract(m.clone(), input.clone(), threads);
                assert_eq!(n, 1, "{shape:?}: not replaced");
                assert!(diff < 2e-6, "{shape:?} with {threads} thread(s): max |diff| {diff}");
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
