//! A direct f32 NCHW convolution and a constant-weight product on one AVX-512
//! register-blocked kernel, for the tract backend (the ops in [`super`] swap them in for
//! tract's own lowering).
//!
//! Why it exists: tract 0.23 lowers these convolutions to a lazy im2col feeding its matrix
//! kernel and reaches 73–88 GFLOP/s on the student's 3×3 convolutions on one core, where
//! onnxruntime's MLAS reaches ≈ 170 (README, "runtime targets"). This computes
//! `out[m, n] = bias[m] + Σ_k w[m, k] · col[k, n]` the way MLAS and BLIS do:
//!
//! - the weights are packed once, at load, in panels of [`MR`] output channels
//!   (`a[panel][k][MR]`, `k` in OIHW order);
//! - per step the input is copied once into a zero-padded buffer, and each panel of
//!   [`NR`] output positions gathers its im2col columns from it (`b[k][NR]`, contiguous
//!   copies of whole output-row segments, no bounds checks);
//! - an `MR × NR` kernel keeps 16 zmm accumulators and does `2·MR` FMAs per `k` from two
//!   vector loads and `MR` broadcasts, and stores the tile (plus bias) straight into the
//!   NCHW output, whose rows are contiguous along the output positions.
//!
//! Several threads split the output positions between them, each with its own column
//! scratch. The arithmetic order per output (sum over `k` in order, then `+ bias`) does
//! not depend on the thread count, so 1 and 2 threads give identical bits.
//!
//! With bf16 products (`with_bf16`, on AVX-512-BF16) the same layouts hold bf16 pairs along `k`
//! (`VDPBF16PS`'s operand: two products per f32 lane), twice the multiply-adds per instruction.
//!
//! One file of ~1,100 lines because the packing, the column gather and the kernels share one
//! layout (`a[panel][k][MR]`, `b[k][NR]`): a change to one is a change to all of them.

/// Output channels per kernel tile.
pub const MR: usize = 8;
/// Output positions per kernel tile (two zmm registers).
pub const NR: usize = 32;
/// Rows of the wider tile for products of at most this many rows (24 accumulators).
pub const MR_FEW: usize = 12;

/// Shape of one 2-D convolution (group 1, NCHW, batch 1).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ConvGeometry {
    pub c_in: usize,
    pub h: usize,
    pub w: usize,
    pub c_out: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: (usize, usize),
    pub dilation: (usize, usize),
    /// Zero padding before the first row and column.
    pub pad_before: (usize, usize),
    pub h_out: usize,
    pub w_out: usize,
}

impl ConvGeometry {
    /// A square `k × k` convolution of a square `hw × hw` input, the same stride and zero
    /// padding on both axes, no dilation.
    pub fn square(c_in: usize, hw: usize, c_out: usize, k: usize, stride: usize, pad: usize) -> ConvGeometry {
        let out = (hw + 2 * pad - k) / stride + 1;
        ConvGeometry {
            c_in,
            h: hw,
            w: hw,
            c_out,
            kh: k,
            kw: k,
            stride: (stride, stride),
            dilation: (1, 1),
            pad_before: (pad, pad),
            h_out: out,
            w_out: out,
        }
    }

    pub fn k(&self) -> usize {
        self.c_in * self.kh * self.kw
    }
    pub fn n(&self) -> usize {
        self.h_out * self.w_out
    }
    /// Multiply-adds of one run.
    pub fn macs(&self) -> usize {
        self.c_out * self.k() * self.n()
    }
    /// Padded input extent: exactly what the output positions and taps reach.
    fn padded(&self) -> (usize, usize) {
        (
            (self.h_out - 1) * self.stride.0 + (self.kh - 1) * self.dilation.0 + 1,
            (self.w_out - 1) * self.stride.1 + (self.kw - 1) * self.dilation.1 + 1,
        )
    }
}

/// One contiguous run of output positions (same output row) inside an `NR` panel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct Segment {
    /// First column of the panel it fills.
    dst: u32,
    /// Offset in the padded input of the first position's top-left tap.
    src: u32,
    len: u32,
}

/// A convolution ready to run: packed weights, padded bias, the gather plan.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PackedConv {
    pub geo: ConvGeometry,
    /// `m_panels × k × MR`, rows past `c_out` zero. Stored as bits so the op can derive
    /// `Hash`/`Eq` (tract's op traits ask for them).
    a: Vec<u32>,
    bias: Vec<u32>,
    /// Per input tap `k`: its offset in the padded input.
    deltas: Vec<u32>,
    segments: Vec<Segment>,
    /// Panel `q`'s segments are `segments[seg_start[q]..seg_start[q + 1]]`.
    seg_start: Vec<u32>,
    /// With bf16 products ([`PackedConv::with_bf16`]): the weights as bf16 pairs along `k`,
    /// `m_panels × k.div_ceil(2) × MR`; empty for f32.
    a16: Vec<u32>,
}

/// Proof that this CPU has AVX-512F: [`Avx512::detect`] is the only way to make one, and
/// the passes that put our packed ops into a graph (`ops::*::replace_*`) each take
/// one, so no op with AVX-512 kernels can be built into a model on a CPU without them.
#[derive(Clone, Copy, Debug)]
pub struct Avx512 {
    _private: (),
}

impl Avx512 {
    pub fn detect() -> Option<Avx512> {
        supported().then_some(Avx512 { _private: () })
    }
}

/// Whether this CPU can run [`PackedConv`]; the caller keeps tract's own convolution
/// where it cannot.
pub fn supported() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

impl PackedConv {
    /// `weights` in OIHW order (`c_out × c_in × kh × kw`), `bias` of `c_out` or empty.
    pub fn new(geo: ConvGeometry, weights: &[f32], bias: &[f32]) -> Result<PackedConv, String> {
        let k = geo.k();
        if weights.len() != geo.c_out * k {
            return Err(format!(
                "kernel has {} values, geometry needs {}",
                weights.len(),
                geo.c_out * k
            ));
        }
        if !bias.is_empty() && bias.len() != geo.c_out {
            return Err(format!(
                "bias has {} values for {} output channels",
                bias.len(),
                geo.c_out
            ));
        }
        if geo.h_out == 0 || geo.w_out == 0 || k == 0 {
            return Err("empty convolution".into());
        }
        let (hp, wp) = geo.padded();
        if geo.c_in * hp * wp >= u32::MAX as usize {
            return Err("input too large".into());
        }
        let m_panels = geo.c_out.div_ceil(MR);
        let mut a = vec![0u32; m_panels * k * MR];
        for m in 0..geo.c_out {
            let (p, r) = (m / MR, m % MR);
            for kk in 0..k {
                a[(p * k + kk) * MR + r] = weights[m * k + kk].to_bits();
            }
        }
        let mut b = vec![0u32; m_panels * MR];
        for (m, v) in bias.iter().enumerate() {
            b[m] = v.to_bits();
        }
        let mut deltas = Vec::with_capacity(k);
        for ci in 0..geo.c_in {
            for ky in 0..geo.kh {
                for kx in 0..geo.kw {
                    deltas.push((ci * hp * wp + ky * geo.dilation.0 * wp + kx * geo.dilation.1) as u32);
                }
            }
        }
        let n = geo.n();
        let mut segments = Vec::new();
        let mut seg_start = vec![0u32];
        for q in 0..n.div_ceil(NR) {
            let mut pos = q * NR;
            let end = ((q + 1) * NR).min(n);
            while pos < end {
                let (oy, ox) = (pos / geo.w_out, pos % geo.w_out);
                let len = (geo.w_out - ox).min(end - pos);
                segments.push(Segment {
                    dst: (pos - q * NR) as u32,
                    src: (oy * geo.stride.0 * wp + ox * geo.stride.1) as u32,
                    len: len as u32,
                });
                pos += len;
            }
            seg_start.push(segments.len() as u32);
        }
        Ok(PackedConv {
            geo,
            a,
            bias: b,
            deltas,
            segments,
            seg_start,
            a16: Vec::new(),
        })
    }

    /// The same convolution with bf16 products: weights and input rounded to bfloat16
    /// (nearest, ties to even), each pair of products added in f32 (`VDPBF16PS`), the sums
    /// and the bias in f32.
    pub fn with_bf16(mut self, _cpu: Avx512Bf16) -> PackedConv {
        self.a16 = pairs_along_k(&self.a, self.geo.k(), MR);
        self
    }

    /// Whether it runs bf16 products.
    pub fn is_bf16(&self) -> bool {
        !self.a16.is_empty()
    }

    /// Panels of [`NR`] output positions.
    pub fn n_panels(&self) -> usize {
        self.seg_start.len() - 1
    }

    /// Floats of padded input [`run`](Self::run) needs.
    pub fn padded_len(&self) -> usize {
        let (hp, wp) = self.geo.padded();
        self.geo.c_in * hp * wp
    }

    /// Floats of column scratch one thread needs (with bf16, the f32 columns and their pairs).
    pub fn scratch_len(&self) -> usize {
        let k = self.geo.k();
        (k + if self.is_bf16() { k.div_ceil(2) } else { 0 }) * NR
    }

    /// Copies the input (`c_in × h × w`) into `padded` with the zero border.
    pub fn pad_input(&self, x: &[f32], padded: &mut [f32]) {
        let g = &self.geo;
        let (hp, wp) = g.padded();
        let (py, px) = g.pad_before;
        padded.fill(0.0);
        for c in 0..g.c_in {
            for iy in 0..g.h {
                let y = iy + py;
                if y >= hp {
                    break;
                }
                let cols = g.w.min(wp.saturating_sub(px));
                let src = &x[(c * g.h + iy) * g.w..][..cols];
                padded[(c * hp + y) * wp + px..][..cols].copy_from_slice(src);
            }
        }
    }

    /// Computes output panels `panels` (of `NR` positions each) into `out`
    /// (`c_out × n`, row-major) from the padded input, using `scratch` (≥ `scratch_len`).
    ///
    /// # Safety
    /// `out` must point at `c_out · n` writable floats that no other thread writes in these
    /// panels' columns, and [`supported`] must be true.
    pub unsafe fn run_panels(
        &self,
        padded: &[f32],
        panels: std::ops::Range<usize>,
        scratch: &mut [f32],
        out: *mut f32,
    ) {
        let g = &self.geo;
        let (k, n, k2) = (g.k(), g.n(), g.k().div_ceil(2));
        let (scratch, pairs) = scratch[..self.scratch_len()].split_at_mut(k * NR);
        // The pairs as u32 lanes: the same 4-byte cells, reinterpreted (f32 and u32 share size
        // and alignment).
        let pairs = std::slice::from_raw_parts_mut(pairs.as_mut_ptr() as *mut u32, pairs.len());
        for q in panels {
            let segs = &self.segments[self.seg_start[q] as usize..self.seg_start[q + 1] as usize];
            let cols = (n - q * NR).min(NR);
            if cols < NR {
                scratch.fill(0.0);
            }
            pack_panel(&self.deltas, segs, g.stride.1, padded, scratch);
            if self.is_bf16() {
                pairs_from_columns(scratch, k, pairs);
            }
            for p in 0..g.c_out.div_ceil(MR) {
                let rows = (g.c_out - p * MR).min(MR);
                let bias = self.bias.as_ptr().add(p * MR) as *const f32;
                let c = out.add(p * MR * n + q * NR);
                if self.is_bf16() {
                    let a = self.a16.as_ptr().add(p * k2 * MR);
                    let z = (bias, std::ptr::null());
                    kernel_bf16::<MR>(k2, a, (1, MR), pairs.as_ptr(), z, c, n, rows, cols);
                } else {
                    let a = self.a.as_ptr().add(p * k * MR) as *const f32;
                    let z = (bias, std::ptr::null());
                    kernel::<MR>(k, a, (1, MR), scratch.as_ptr(), z, c, n, rows, cols);
                }
            }
        }
    }

    /// Single-threaded run over every panel (`out.len() == c_out · n`).
    pub fn run(&self, x: &[f32], out: &mut [f32], padded: &mut Vec<f32>, scratch: &mut Vec<f32>) {
        assert!(supported(), "PackedConv::run needs AVX-512F");
        assert_eq!(x.len(), self.geo.c_in * self.geo.h * self.geo.w);
        assert_eq!(out.len(), self.geo.c_out * self.geo.n());
        padded.resize(self.padded_len(), 0.0);
        scratch.resize(self.scratch_len(), 0.0);
        self.pad_input(x, padded);
        // SAFETY: `out` is exclusively borrowed and has c_out·n floats; AVX-512F checked.
        unsafe { self.run_panels(padded, 0..self.n_panels(), scratch, out.as_mut_ptr()) }
    }
}

/// `out[m, n] = Σ_k x[m, k] · w[k, n]` for a constant `w` (a linear layer's weights):
/// `w` packed once in [`NR`]-column panels; `x` is read in place, [`MR`] rows at a time.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PackedLinear {
    pub m: usize,
    pub k: usize,
    pub n: usize,
    /// Rows per kernel tile: [`MR`], or [`MR_FEW`] when all of `m` fits one such tile (the
    /// few-token products, memory-bound, then read the weights once instead of twice).
    tile: usize,
    /// `n_panels × k × NR` as bits, columns past `n` zero.
    b: Vec<u32>,
    /// Per-column bias (`n_panels × NR` as bits), added after the product.
    bias: Option<Vec<u32>>,
    /// With bf16 products ([`PackedLinear::with_bf16`]): the weights as bf16 pairs along
    /// `k`, `n_panels × k.div_ceil(2) × NR`; empty for f32.
    b16: Vec<u32>,
}

impl PackedLinear {
    /// `w` row-major `k × n`.
    pub fn new(m: usize, k: usize, n: usize, w: &[f32]) -> Result<PackedLinear, String> {
        if w.len() != k * n {
            return Err(format!("weights have {} values, {k}×{n} needs {}", w.len(), k * n));
        }
        if m == 0 || k == 0 || n == 0 {
            return Err("empty product".into());
        }
        let mut b = vec![0u32; n.div_ceil(NR) * k * NR];
        for kk in 0..k {
            for j in 0..n {
                b[((j / NR) * k + kk) * NR + j % NR] = w[kk * n + j].to_bits();
            }
        }
        let tile = if m <= MR_FEW { MR_FEW } else { MR };
        Ok(PackedLinear {
            m,
            k,
            n,
            tile,
            b,
            bias: None,
            b16: Vec::new(),
        })
    }

    /// The same product with bf16 products (as [`PackedConv::with_bf16`]): `x` is rounded to
    /// bf16 pairs once per run ([`PackedLinear::pairs_of`]), the weights here.
    pub fn with_bf16(mut self, _cpu: Avx512Bf16) -> PackedLinear {
        self.b16 = pairs_along_k(&self.b, self.k, NR);
        self
    }

    /// Whether it runs bf16 products.
    pub fn is_bf16(&self) -> bool {
        !self.b16.is_empty()
    }

    /// Values of the bf16 pairs of `x` ([`PackedLinear::pairs_of`]).
    pub fn pairs_len(&self) -> usize {
        self.m * self.k.div_ceil(2)
    }

    /// `x` (`m × k`) as the bf16 pairs [`PackedLinear::run_tiles_bf16`] reads.
    pub fn pairs_of(&self, _cpu: Avx512Bf16, x: &[f32], out: &mut [u32]) {
        assert!(x.len() == self.m * self.k && out.len() == self.pairs_len());
        // SAFETY: sizes checked; the token proves AVX-512F/BW/BF16.
        unsafe { pairs_from_rows(x, self.m, self.k, out) }
    }

    /// [`PackedLinear::run_tiles`] with bf16 products, from `x`'s pairs.
    ///
    /// # Safety
    /// As [`PackedLinear::run_tiles`], with `x16` of [`PackedLinear::pairs_len`] values and a
    /// [`PackedLinear::with_bf16`] product.
    pub unsafe fn run_tiles_bf16(&self, x16: &[u32], tiles: std::ops::Range<usize>, out: *mut f32) {
        debug_assert!(self.is_bf16() && x16.len() == self.pairs_len());
        static ZERO_BIAS: [f32; MR_FEW] = [0.0; MR_FEW];
        let (t, np, k2) = (self.tile, self.n_panels(), self.k.div_ceil(2));
        for u in tiles {
            let (p, q) = (u / np, u % np);
            let rows = (self.m - p * t).min(t);
            let a = x16.as_ptr().add(p * t * k2);
            let cols = (self.n - q * NR).min(NR);
            let b = self.b16.as_ptr().add(q * k2 * NR);
            let c = out.add(p * t * self.n + q * NR);
            let col_bias = match &self.bias {
                Some(b) => b.as_ptr().add(q * NR) as *const f32,
                None => std::ptr::null(),
            };
            let z = (ZERO_BIAS.as_ptr(), col_bias);
            if t == MR_FEW {
                kernel_bf16::<MR_FEW>(k2, a, (k2, 1), b, z, c, self.n, rows, cols);
            } else {
                kernel_bf16::<MR>(k2, a, (k2, 1), b, z, c, self.n, rows, cols);
            }
        }
    }

    /// Adds `bias[j]` to every row's column `j` (`bias.len() == n`).
    pub fn with_bias(mut self, bias: &[f32]) -> Result<PackedLinear, String> {
        if bias.len() != self.n {
            return Err(format!("bias has {} values for {} columns", bias.len(), self.n));
        }
        let mut b = vec![0u32; self.n_panels() * NR];
        for (d, v) in b.iter_mut().zip(bias) {
            *d = v.to_bits();
        }
        self.bias = Some(b);
        Ok(self)
    }

    pub fn m_panels(&self) -> usize {
        self.m.div_ceil(self.tile)
    }

    /// Column panels of [`NR`].
    pub fn n_panels(&self) -> usize {
        self.n.div_ceil(NR)
    }

    pub fn macs(&self) -> usize {
        self.m * self.k * self.n
    }

    /// Tiles `tiles` of `out` (`m × n`, row-major) from `x` (`m × k`, row-major); tile `u`
    /// is row panel `u / n_panels`, column panel `u % n_panels`.
    ///
    /// # Safety
    /// `x` must hold `m · k` floats, `out` point at `m · n` writable floats no other thread
    /// writes in these tiles, and [`supported`] must be true.
    pub unsafe fn run_tiles(&self, x: &[f32], tiles: std::ops::Range<usize>, out: *mut f32) {
        debug_assert_eq!(x.len(), self.m * self.k);
        static ZERO_BIAS: [f32; MR_FEW] = [0.0; MR_FEW];
        let (t, np) = (self.tile, self.n_panels());
        for u in tiles {
            let (p, q) = (u / np, u % np);
            let rows = (self.m - p * t).min(t);
            let a = x.as_ptr().add(p * t * self.k);
            let cols = (self.n - q * NR).min(NR);
            let b = self.b.as_ptr().add(q * self.k * NR) as *const f32;
            let c = out.add(p * t * self.n + q * NR);
            let col_bias = match &self.bias {
                Some(b) => b.as_ptr().add(q * NR) as *const f32,
                None => std::ptr::null(),
            };
            let (ab, z) = ((self.k, 1), (ZERO_BIAS.as_ptr(), col_bias));
            if t == MR_FEW {
                kernel::<MR_FEW>(self.k, a, ab, b, z, c, self.n, rows, cols);
            } else {
                kernel::<MR>(self.k, a, ab, b, z, c, self.n, rows, cols);
            }
        }
    }

    /// Single-threaded run (`out.len() == m · n`).
    pub fn run(&self, x: &[f32], out: &mut [f32]) {
        assert!(supported(), "PackedLinear::run needs AVX-512F");
        assert_eq!(x.len(), self.m * self.k);
        assert_eq!(out.len(), self.m * self.n);
        let tiles = 0..self.m_panels() * self.n_panels();
        if self.is_bf16() {
            let cpu = Avx512Bf16::detect().expect("a bf16 product was built with the token");
            let mut x16 = vec![0u32; self.pairs_len()];
            self.pairs_of(cpu, x, &mut x16);
            // SAFETY: sizes checked, `out` exclusively borrowed, AVX-512-BF16 checked.
            return unsafe { self.run_tiles_bf16(&x16, tiles, out.as_mut_ptr()) };
        }
        // SAFETY: sizes checked, `out` exclusively borrowed, AVX-512F checked.
        unsafe { self.run_tiles(x, tiles, out.as_mut_ptr()) }
    }
}

/// Gathers one panel's im2col columns: `scratch[k][dst..dst + len]` from the padded input
/// at `src + deltas[k]` (stride `sw` along the row), with masked 16-lane copies.
///
/// # Safety
/// The CPU has AVX-512F. `scratch` holds `deltas.len() * NR` values; for every segment and
/// every delta, the `len` input positions it reads (`src + delta + i * sw`, `i < len`) are
/// inside `input`, and `dst + len <= NR`: the padding computed when the op was built
/// guarantees both for inputs of the shape it was built for.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pack_panel(deltas: &[u32], segs: &[Segment], sw: usize, padded: &[f32], scratch: &mut [f32]) {
    use std::arch::x86_64::*;
    let mask = |n: usize| -> __mmask16 {
        if n >= 16 {
            0xffff
        } else {
            ((1u32 << n) - 1) as u16
        }
    };
    // Even lanes of two registers: the stride-2 gather.
    let evens = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let base = padded.as_ptr();
    let end = padded.len();
    for (kk, &d) in deltas.iter().enumerate() {
        let row = scratch.as_mut_ptr().add(kk * NR);
        for s in segs {
            let src = (s.src + d) as usize;
            let (dst, len) = (s.dst as usize, s.len as usize);
            debug_assert!(src + (len - 1) * sw < end);
            let mut t = 0;
            while t < len {
                let n = (len - t).min(16);
                let m = mask(n);
                let at = src + t * sw;
                let v = match sw {
                    1 => _mm512_maskz_loadu_ps(m, base.add(at)),
                    2 => {
                        // Lanes 0..2n-1 of the 32 from `at`, never past the buffer's end.
                        let avail = end - at;
                        let lo = _mm512_maskz_loadu_ps(mask(avail), base.add(at));
                        let hi = if avail > 16 {
                            _mm512_maskz_loadu_ps(mask(avail - 16), base.add(at + 16))
                        } else {
                            _mm512_setzero_ps()
                        };
                        _mm512_permutex2var_ps(lo, evens, hi)
                    }
                    _ => {
                        let mut lanes = [0f32; 16];
                        for (i, l) in lanes.iter_mut().enumerate().take(n) {
                            *l = *base.add(at + i * sw);
                        }
                        _mm512_loadu_ps(lanes.as_ptr())
                    }
                };
                _mm512_mask_storeu_ps(row.add(dst + t), m, v);
                t += n;
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn pack_panel(_: &[u32], _: &[Segment], _: usize, _: &[f32], _: &mut [f32]) {
    unreachable!("PackedConv is only built where supported() is true")
}

/// One R x 32 tile of C = A·B + bias (+ col_bias), k deep.
///
/// # Safety
/// The CPU has AVX-512F. `a` points to `rows` rows (`rows >= 1`, `rows <= R`) of `k`
/// readable values at stride `rs_a` between rows and `cs_a` between values; `b` to `k * NR`
/// readable values (a packed panel); `bias` to `rows` values; `col_bias` is null or points
/// to `cols` values; `c` points to `rows` rows of `cols` writable values at stride `ldc`
/// (`1 <= cols <= 32`), not aliased by the inputs. Lanes past `cols` are neither read nor
/// written (masked), and their addresses are only formed with `wrapping_add`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel<const R: usize>(
    k: usize,
    a: *const f32,
    (rs_a, cs_a): (usize, usize),
    b: *const f32,
    (bias, col_bias): (*const f32, *const f32),
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
) {
    use std::arch::x86_64::*;
    // Row r of the A tile at a + r·rs_a, its k-th value cs_a further per k; rows past
    // `rows` read the last valid row (their results are never stored).
    let ar: [*const f32; R] = std::array::from_fn(|r| a.add(r.min(rows - 1) * rs_a));
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    for kk in 0..k {
        // 16 k-steps ahead: past the end of B for the last 16, so wrapping_add (an
        // out-of-allocation `add` is undefined behaviour even if never dereferenced; a
        // prefetch of any address does not fault)
        _mm_prefetch::<_MM_HINT_T0>(b.wrapping_add(kk * NR + 16 * NR) as *const i8);
        _mm_prefetch::<_MM_HINT_T0>(b.wrapping_add(kk * NR + 16 * NR + 16) as *const i8);
        let b0 = _mm512_loadu_ps(b.add(kk * NR));
        let b1 = _mm512_loadu_ps(b.add(kk * NR + 16));
        for r in 0..R {
            let av = _mm512_set1_ps(*ar[r].add(kk * cs_a));
            acc[r][0] = _mm512_fmadd_ps(av, b0, acc[r][0]);
            acc[r][1] = _mm512_fmadd_ps(av, b1, acc[r][1]);
        }
    }
    store_tile(&acc, (bias, col_bias), c, ldc, rows, cols);
}

/// Stores an `R × 32` tile of accumulators (plus the row bias and, if not null, the column
/// bias) into `c`: [`kernel`]'s and [`kernel_bf16`]'s end, under their contracts.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn store_tile<const R: usize>(
    acc: &[[std::arch::x86_64::__m512; 2]; R],
    (bias, col_bias): (*const f32, *const f32),
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
) {
    use std::arch::x86_64::*;
    let m0: __mmask16 = if cols >= 16 {
        0xffff
    } else {
        ((1u32 << cols) - 1) as u16
    };
    let m1: __mmask16 = if cols >= 32 {
        0xffff
    } else if cols > 16 {
        ((1u32 << (cols - 16)) - 1) as u16
    } else {
        0
    };
    // A per-column bias (a linear layer's), when there is one, after the per-row one.
    let (cb0, cb1) = if col_bias.is_null() {
        (_mm512_setzero_ps(), _mm512_setzero_ps())
    } else {
        (
            _mm512_maskz_loadu_ps(m0, col_bias),
            // with cols <= 16 this lane group is masked off (m1 = 0) and may lie past the end
            _mm512_maskz_loadu_ps(m1, col_bias.wrapping_add(16)),
        )
    };
    for (r, acc) in acc.iter().enumerate().take(rows) {
        let bv = _mm512_set1_ps(*bias.add(r));
        let row = c.add(r * ldc);
        _mm512_mask_storeu_ps(row, m0, _mm512_add_ps(_mm512_add_ps(acc[0], bv), cb0));
        _mm512_mask_storeu_ps(
            row.wrapping_add(16), // masked off (m1 = 0) where it would lie past the row's end
            m1,
            _mm512_add_ps(_mm512_add_ps(acc[1], bv), cb1),
        );
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel<const R: usize>(
    _: usize,
    _: *const f32,
    _: (usize, usize),
    _: *const f32,
    _: (*const f32, *const f32),
    _: *mut f32,
    _: usize,
    _: usize,
    _: usize,
) {
    unreachable!("PackedConv is only built where supported() is true")
}

/// Proof that this CPU has AVX-512-BF16 (and the AVX-512F/BW around it):
/// [`Avx512Bf16::detect`] is the only way to make one, and only with one can a
/// [`PackedConv`] or [`PackedLinear`] be switched to bf16 products.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Avx512Bf16 {
    _private: (),
}

impl Avx512Bf16 {
    pub fn detect() -> Option<Avx512Bf16> {
        bf16_supported().then_some(Avx512Bf16 { _private: () })
    }
}

/// Whether this CPU runs the bf16 kernels (`VDPBF16PS`: pairs of bf16 products added into
/// f32 lanes; AVX-512BW for the pair interleave).
pub fn bf16_supported() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `x` rounded to bfloat16 (round to nearest, ties to even; what `VCVTNEPS2BF16` does with
/// normal numbers), as its 16 bits.
pub fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// The f32 a bfloat16 stands for.
pub fn bf16_value(bits: u16) -> f32 {
    f32::from_bits((bits as u32) << 16)
}

/// Two bf16 in one u32 lane, `VDPBF16PS`'s operand layout: `lo` (an even `k`) in the low half.
fn pair(lo: f32, hi: f32) -> u32 {
    bf16_bits(lo) as u32 | (bf16_bits(hi) as u32) << 16
}

/// Packed f32 panels `v[panel][k][width]` (as bits) as bf16 pairs along `k`,
/// `[panel][k.div_ceil(2)][width]` (a missing last row is 0): the weights' layout of
/// [`PackedConv`] (`width` [`MR`]) and of [`PackedLinear`] (`width` [`NR`]) for [`kernel_bf16`].
fn pairs_along_k(v: &[u32], k: usize, width: usize) -> Vec<u32> {
    let (k2, panels) = (k.div_ceil(2), v.len() / (k * width));
    let at = |p: usize, kk: usize, j: usize| {
        if kk < k {
            f32::from_bits(v[(p * k + kk) * width + j])
        } else {
            0.0
        }
    };
    let mut out = vec![0u32; panels * k2 * width];
    for p in 0..panels {
        for q in 0..k2 {
            for j in 0..width {
                out[(p * k2 + q) * width + j] = pair(at(p, 2 * q, j), at(p, 2 * q + 1, j));
            }
        }
    }
    out
}

/// Converts an f32 column panel `cols[k][NR]` into bf16 pairs `pairs[k.div_ceil(2)][NR]`
/// (lane `n` of pair row `p`: rows `2p` and `2p + 1` at position `n`; a missing last row is 0).
///
/// # Safety
/// The CPU has AVX-512F/BW/BF16; `cols` holds `k * NR` values and `pairs` `k.div_ceil(2) * NR`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn pairs_from_columns(cols: &[f32], k: usize, pairs: &mut [u32]) {
    use std::arch::x86_64::*;
    // [lo0..lo15, hi0..hi15] -> [lo0, hi0, lo1, hi1, ...]
    let interleave = _mm512_set_epi16(
        31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1,
        16, 0,
    );
    debug_assert!(cols.len() >= k * NR && pairs.len() >= k.div_ceil(2) * NR);
    for p in 0..k.div_ceil(2) {
        let lo = cols.as_ptr().add(2 * p * NR);
        for h in 0..NR / 16 {
            let l = _mm512_loadu_ps(lo.add(16 * h));
            let u = if 2 * p + 1 < k {
                _mm512_loadu_ps(lo.add(NR + 16 * h))
            } else {
                _mm512_setzero_ps()
            };
            let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(u, l));
            let v = _mm512_permutexvar_epi16(interleave, both);
            _mm512_storeu_si512(pairs.as_mut_ptr().add(p * NR + 16 * h) as *mut _, v);
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn pairs_from_columns(_: &[f32], _: usize, _: &mut [u32]) {
    unreachable!("bf16 kernels are only switched on where bf16_supported() is true")
}

/// The rows of `x` (`m × k`, row-major) as bf16 pairs, `m × k.div_ceil(2)` (an odd `k`
/// ends each row with a 0).
///
/// # Safety
/// The CPU has AVX-512F/BW/BF16; `x` holds `m * k` values and `out` `m * k.div_ceil(2)`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn pairs_from_rows(x: &[f32], m: usize, k: usize, out: &mut [u32]) {
    use std::arch::x86_64::*;
    let k2 = k.div_ceil(2);
    debug_assert!(x.len() >= m * k && out.len() >= m * k2);
    for i in 0..m {
        let row = &x[i * k..(i + 1) * k];
        let dst = out.as_mut_ptr().add(i * k2) as *mut u16;
        let mut j = 0;
        while j + 16 <= k {
            let v: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(_mm512_loadu_ps(row.as_ptr().add(j))));
            _mm256_storeu_si256(dst.add(j) as *mut __m256i, v);
            j += 16;
        }
        for (t, &v) in row.iter().enumerate().skip(j) {
            *dst.add(t) = bf16_bits(v);
        }
        if k % 2 == 1 {
            *dst.add(k) = 0;
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn pairs_from_rows(_: &[f32], _: usize, _: usize, _: &mut [u32]) {
    unreachable!("bf16 kernels are only switched on where bf16_supported() is true")
}

/// [`kernel`] with bf16 products: one `R × 32` tile of `C = A·B + bias (+ col_bias)` where A
/// and B hold bf16 pairs along `k` (`k2` pairs), accumulated in f32 by `VDPBF16PS`.
///
/// # Safety
/// As [`kernel`], with `k2` pairs in place of `k` values (u32 each) and AVX-512-BF16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_bf16<const R: usize>(
    k2: usize,
    a: *const u32,
    (rs_a, cs_a): (usize, usize),
    b: *const u32,
    bias: (*const f32, *const f32),
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
) {
    use std::arch::x86_64::*;
    let ar: [*const u32; R] = std::array::from_fn(|r| a.add(r.min(rows - 1) * rs_a));
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    for kk in 0..k2 {
        _mm_prefetch::<_MM_HINT_T0>(b.wrapping_add(kk * NR + 16 * NR) as *const i8);
        _mm_prefetch::<_MM_HINT_T0>(b.wrapping_add(kk * NR + 16 * NR + 16) as *const i8);
        let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(kk * NR) as *const _));
        let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(kk * NR + 16) as *const _));
        for r in 0..R {
            let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(*ar[r].add(kk * cs_a) as i32));
            acc[r][0] = _mm512_dpbf16_ps(acc[r][0], av, b0);
            acc[r][1] = _mm512_dpbf16_ps(acc[r][1], av, b1);
        }
    }
    store_tile(&acc, bias, c, ldc, rows, cols);
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_bf16<const R: usize>(
    _: usize,
    _: *const u32,
    _: (usize, usize),
    _: *const u32,
    _: (*const f32, *const f32),
    _: *mut f32,
    _: usize,
    _: usize,
    _: usize,
) {
    unreachable!("bf16 kernels are only switched on where bf16_supported() is true")
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::pool::share;

    fn reference(g: &ConvGeometry, x: &[f32], w: &[f32], bias: &[f32]) -> Vec<f32> {
        let mut out = vec![0f64; g.c_out * g.n()];
        for m in 0..g.c_out {
            for oy in 0..g.h_out {
                for ox in 0..g.w_out {
                    let mut s = bias.get(m).copied().unwrap_or(0.0) as f64;
                    for ci in 0..g.c_in {
                        for ky in 0..g.kh {
                            for kx in 0..g.kw {
                                let iy = (oy * g.stride.0 + ky * g.dilation.0) as isize - g.pad_before.0 as isize;
                                let ix = (ox * g.stride.1 + kx * g.dilation.1) as isize - g.pad_before.1 as isize;
                                if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
                                    continue;
                                }
                                let xv = x[(ci * g.h + iy as usize) * g.w + ix as usize] as f64;
                                s += xv * w[((m * g.c_in + ci) * g.kh + ky) * g.kw + kx] as f64;
                            }
                        }
                    }
                    out[m * g.n() + oy * g.w_out + ox] = s;
                }
            }
        }
        out.into_iter().map(|v| v as f32).collect()
    }

    /// Seeded values in [-1, 1) (xorshift), shared with the ops' tests.
    pub(crate) fn values(n: usize, seed: u64) -> Vec<f32> {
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

    fn check(g: ConvGeometry) {
        let x = values(g.c_in * g.h * g.w, 1);
        let w = values(g.c_out * g.k(), 2);
        let bias = values(g.c_out, 3);
        let want = reference(&g, &x, &w, &bias);
        let conv = PackedConv::new(g.clone(), &w, &bias).unwrap();
        let mut got = vec![f32::NAN; want.len()];
        conv.run(&x, &mut got, &mut Vec::new(), &mut Vec::new());
        let worst = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        let tol = 1e-5 * (g.k() as f32).sqrt();
        assert!(worst <= tol, "{g:?}: max |diff| {worst} > {tol}");
    }

    #[test]
    fn matches_a_direct_convolution_on_the_students_shapes_and_edges() {
        if !supported() {
            eprintln!("skipped: no AVX-512F on this CPU");
            return;
        }
        check(ConvGeometry::square(3, 32, 16, 7, 2, 3)); // stem-like: 7×7 stride 2
        check(ConvGeometry::square(16, 16, 16, 3, 1, 1)); // 3×3, one panel per 16-wide... two rows per panel
        check(ConvGeometry::square(16, 8, 24, 3, 1, 1)); // 8-wide rows: four segments per panel
        check(ConvGeometry::square(8, 9, 13, 3, 2, 1)); // odd sizes: partial m panel, partial n panel
        check(ConvGeometry::square(8, 8, 8, 1, 2, 0)); // 1×1 stride-2 downsample
        check(ConvGeometry::square(5, 7, 3, 3, 1, 0)); // no padding, c_out < MR
        let mut g = ConvGeometry::square(4, 11, 9, 3, 1, 2);
        g.dilation = (2, 2);
        g.h_out = 11;
        g.w_out = 11;
        check(g); // dilated
    }

    #[test]
    fn linear_matches_a_direct_product_with_partial_panels() {
        if !supported() {
            eprintln!("skipped: no AVX-512F on this CPU");
            return;
        }
        for (m, k, n) in [(257, 256, 256), (9, 33, 70), (1, 5, 1), (8, 64, 32)] {
            let x = values(m * k, 5);
            let w = values(k * n, 6);
            let bias = values(n, 7);
            let lin = PackedLinear::new(m, k, n, &w).unwrap().with_bias(&bias).unwrap();
            let mut got = vec![f32::NAN; m * n];
            lin.run(&x, &mut got);
            let tiles = lin.m_panels() * lin.n_panels();
            for threads in 2..4 {
                let mut split = vec![f32::NAN; m * n];
                for t in 0..threads {
                    // SAFETY: sizes as run() checks; the tiles of different t are disjoint.
                    unsafe { lin.run_tiles(&x, share(tiles, t, threads), split.as_mut_ptr()) };
                }
                assert_eq!(split, got, "({m},{k},{n}) split over {threads}");
            }
            for i in 0..m {
                for j in 0..n {
                    let want: f64 = bias[j] as f64
                        + (0..k)
                            .map(|kk| x[i * k + kk] as f64 * w[kk * n + j] as f64)
                            .sum::<f64>();
                    let d = (want as f32 - got[i * n + j]).abs();
                    assert!(
                        d <= 1e-5 * (k as f32).sqrt(),
                        "({m},{k},{n}) at ({i},{j}): {want} vs {}",
                        got[i * n + j]
                    );
                }
            }
        }
    }

    /// `v` rounded to bf16 and back: what the bf16 kernels multiply.
    fn rounded(v: &[f32]) -> Vec<f32> {
        v.iter().map(|&x| bf16_value(bf16_bits(x))).collect()
    }

    #[test]
    fn bf16_rounds_to_nearest_even() {
        assert_eq!(bf16_bits(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even mantissa (1.0)
        assert_eq!(bf16_bits(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(bf16_bits(1.0 + 3.0 / 256.0), 0x3f82);
        assert_eq!(bf16_value(bf16_bits(-2.5)), -2.5);
        assert!(bf16_value(bf16_bits(f32::NAN)).is_nan());
    }

    /// The bf16 convolution is the convolution of the bf16-rounded input and weights with
    /// f32 sums: against that reference it is as close as the f32 kernel is to its own, and
    /// it stays within bf16's rounding of the f32 convolution.
    fn check_bf16(g: ConvGeometry) {
        let cpu = Avx512Bf16::detect().unwrap();
        let x = values(g.c_in * g.h * g.w, 1);
        let w = values(g.c_out * g.k(), 2);
        let bias = values(g.c_out, 3);
        let want = reference(&g, &rounded(&x), &rounded(&w), &bias);
        let conv = PackedConv::new(g.clone(), &w, &bias).unwrap().with_bf16(cpu);
        assert!(conv.is_bf16());
        let mut got = vec![f32::NAN; want.len()];
        conv.run(&x, &mut got, &mut Vec::new(), &mut Vec::new());
        let worst = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        let tol = 1e-5 * (g.k() as f32).sqrt();
        assert!(
            worst <= tol,
            "{g:?}: max |diff| {worst} > {tol} against the bf16-rounded reference"
        );
        let exact = reference(&g, &x, &w, &bias);
        let off = exact.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        // each product off by at most ~2 · 2^-9 relative; random signs: ~sqrt(k) of them add up
        let loose = 4.0 * (g.k() as f32).sqrt() / 512.0;
        assert!(
            off > 0.0 && off <= loose,
            "{g:?}: {off} from the f32 convolution (bound {loose})"
        );
    }

    #[test]
    fn bf16_convolution_is_the_rounded_convolution_on_the_students_shapes_and_edges() {
        if !bf16_supported() {
            eprintln!("skipped: no AVX-512-BF16 on this CPU");
            return;
        }
        check_bf16(ConvGeometry::square(3, 32, 16, 7, 2, 3)); // k = 147: odd, the last pair half empty
        check_bf16(ConvGeometry::square(16, 16, 16, 3, 1, 1));
        check_bf16(ConvGeometry::square(16, 8, 24, 3, 1, 1));
        check_bf16(ConvGeometry::square(8, 9, 13, 3, 2, 1)); // partial m and n panels
        check_bf16(ConvGeometry::square(8, 8, 8, 1, 2, 0)); // k = 8
        check_bf16(ConvGeometry::square(5, 7, 3, 3, 1, 0)); // k = 45
    }

    #[test]
    fn bf16_linear_is_the_rounded_product_and_splits_over_threads_to_the_same_bits() {
        if !bf16_supported() {
            eprintln!("skipped: no AVX-512-BF16 on this CPU");
            return;
        }
        let cpu = Avx512Bf16::detect().unwrap();
        for (m, k, n) in [(257, 256, 256), (9, 33, 70), (1, 5, 1), (8, 64, 32), (13, 17, 40)] {
            let x = values(m * k, 5);
            let w = values(k * n, 6);
            let bias = values(n, 7);
            let lin = PackedLinear::new(m, k, n, &w)
                .unwrap()
                .with_bias(&bias)
                .unwrap()
                .with_bf16(cpu);
            let mut got = vec![f32::NAN; m * n];
            lin.run(&x, &mut got);
            let mut x16 = vec![0u32; lin.pairs_len()];
            lin.pairs_of(cpu, &x, &mut x16);
            let tiles = lin.m_panels() * lin.n_panels();
            for threads in 2..4 {
                let mut split = vec![f32::NAN; m * n];
                for t in 0..threads {
                    // SAFETY: sizes as run() checks; the tiles of different t are disjoint.
                    unsafe { lin.run_tiles_bf16(&x16, share(tiles, t, threads), split.as_mut_ptr()) };
                }
                assert_eq!(split, got, "({m},{k},{n}) split over {threads}");
            }
            let (xr, wr) = (rounded(&x), rounded(&w));
            for i in 0..m {
                for j in 0..n {
                    let want: f64 = bias[j] as f64
                        + (0..k)
                            .map(|kk| xr[i * k + kk] as f64 * wr[kk * n + j] as f64)
                            .sum::<f64>();
                    let d = (want as f32 - got[i * n + j]).abs();
                    assert!(
                        d <= 1e-5 * (k as f32).sqrt(),
                        "({m},{k},{n}) at ({i},{j}): {want} vs {}",
                        got[i * n + j]
                    );
                }
            }
        }
    }

    #[test]
    fn thread_split_covers_every_panel_once() {
        let conv = PackedConv::new(ConvGeometry::square(2, 20, 2, 3, 1, 1), &values(36, 4), &[]).unwrap();
        for threads in 1..5 {
            let mut next = 0;
            for t in 0..threads {
                let r = share(conv.n_panels(), t, threads);
                assert_eq!(r.start, next);
                next = r.end;
            }
            assert_eq!(next, conv.n_panels());
        }
    }

    #[test]
    fn refuses_a_kernel_of_the_wrong_size() {
        let err = PackedConv::new(ConvGeometry::square(2, 8, 4, 3, 1, 1), &[0.0; 10], &[]).unwrap_err();
        assert!(err.contains("kernel has 10 values"), "{err}");
    }
}
