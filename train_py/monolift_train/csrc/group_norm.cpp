// Training-only CPU kernels: GroupNorm, optionally + a residual and + ReLU, and the stem's
// max_pool2d(relu(GroupNorm(x)), 3, 2, 1), forward and backward, on NCHW-contiguous or
// channels-last (NHWC) maps, each kept in its layout (see monolift_train/norm_kernel.py for
// why and how; the NHWC kernels are further down).
//
// NCHW: one task per (sample, group): its c/G channels are one contiguous run of c/G*h*w values
// (a few KB at our sizes), so every pass after the first reads it from L1/L2. Forward: the
// mean, the variance about it (two passes, no E[x^2] - mean^2 cancellation), then
// y = max(a*x + b (+ skip), 0) with a = gamma*rstd, b = beta - mean*a per channel. Backward:
// the per-channel sums of dz and dz*x (dz = dL/d(GroupNorm output), masked by the ReLU),
// then dx = A*dz + B*x + C per channel, and dskip = dz. Sums accumulate in float (double
// for double maps); bfloat16 is read and written as such, computed in float.
#include <torch/extension.h>

#include <ATen/Parallel.h>
#include <c10/util/BFloat16.h>

#include <cmath>
#include <cstdint>
#include <limits>
#include <type_traits>
#include <vector>

namespace {

template <typename T>
struct Acc {
  using type = float;
};
template <>
struct Acc<double> {
  using type = double;
};

template <typename A, typename T>
inline A widen(T v) {
  return static_cast<A>(v);
}

template <typename O, typename A>
inline O narrow(A v) {
  return static_cast<O>(v);
}

// Every task's chunk is len = (C/G)*HW values; aim for ~64K values per parallel_for grain.
inline int64_t grain_for(int64_t len) { return std::max<int64_t>(1, (int64_t{1} << 16) / std::max<int64_t>(len, 1)); }

// One group's mean and 1/sqrt(var + eps) (biased variance), over its len values: the mean,
// then the variance about it (two passes over a run that sits in L1/L2).
template <typename T, typename A>
inline void group_stats(const T* xp, int64_t len, double eps, A& mean, A& rstd) {
  A s = 0;
#pragma omp simd reduction(+ : s)
  for (int64_t i = 0; i < len; ++i) s += widen<A>(xp[i]);
  mean = s / static_cast<A>(len);
  A q = 0;
  const A mu = mean;
#pragma omp simd reduction(+ : q)
  for (int64_t i = 0; i < len; ++i) {
    const A d = widen<A>(xp[i]) - mu;
    q += d * d;
  }
  rstd = A(1) / std::sqrt(q / static_cast<A>(len) + static_cast<A>(eps));
}

template <typename T, typename O>
void forward_kernel(const T* x, const O* skip, O* y, const typename Acc<T>::type* w, const typename Acc<T>::type* b,
                    typename Acc<T>::type* mean_out, typename Acc<T>::type* rstd_out, int64_t N, int64_t C, int64_t HW,
                    int64_t G, double eps, bool relu) {
  using A = typename Acc<T>::type;
  const int64_t cg = C / G, len = cg * HW;
  at::parallel_for(0, N * G, grain_for(len), [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) {
      const int64_t n = task / G, g = task % G;
      const int64_t off = (n * C + g * cg) * HW;
      const T* xp = x + off;
      A mean, rstd;
      group_stats(xp, len, eps, mean, rstd);
      mean_out[task] = mean;
      rstd_out[task] = rstd;
      for (int64_t j = 0; j < cg; ++j) {
        const int64_t c = g * cg + j;
        const A a = rstd * w[c];
        const A sh = b[c] - mean * a;
        const T* xc = xp + j * HW;
        O* yc = y + off + j * HW;
        if (skip != nullptr) {
          const O* sc = skip + off + j * HW;
#pragma omp simd
          for (int64_t i = 0; i < HW; ++i) {
            A v = std::fma(a, widen<A>(xc[i]), sh) + widen<A>(sc[i]);
            if (relu) v = v < 0 ? A(0) : v;
            yc[i] = narrow<O>(v);
          }
        } else {
#pragma omp simd
          for (int64_t i = 0; i < HW; ++i) {
            A v = std::fma(a, widen<A>(xc[i]), sh);
            if (relu) v = v < 0 ? A(0) : v;
            yc[i] = narrow<O>(v);
          }
        }
      }
    }
  });
}

// The GroupNorm gradient from dz's sums over one channel (sum dz, sum dz*x): its dgamma
// (sum dz*x_hat) and dbeta (sum dz) parts, and the group's running sums of gamma*dz (gs) and
// gamma*dz*x_hat (gsx).
template <typename A>
inline void channel_grads(A sdy, A sdyx, A mean, A rstd, A gamma, A* dw, A* db, A& gs, A& gsx) {
  const A sdyxh = (sdyx - mean * sdy) * rstd;
  *dw = sdyxh;
  *db = sdy;
  gs += sdy * gamma;
  gsx += sdyxh * gamma;
}

// dx = rstd*gamma*dz - rstd*gs/M - (x - mean)*rstd^2*gsx/M = A*dz + B*x + C over a group of
// M values: its B (cb) and C (cc); A is rstd*gamma per channel.
template <typename A>
inline void group_coefs(A gs, A gsx, A mean, A rstd, int64_t len, A& cb, A& cc) {
  const A m = static_cast<A>(len);
  cb = -rstd * rstd * gsx / m;
  cc = -rstd * gs / m - cb * mean;
}

// One channel's dx = A*dz + B*x + C (and dskip = dz). MASK 0: dz = dout; 1: where the saved
// output is > 0; 2: where fma(a, x, b) > 0 (the forward's own pre-ReLU value).
template <int MASK, bool DSKIP, typename T, typename O, typename A>
inline void dx_row(const T* xc, const O* dc, const O* oc, T* dxc, O* dsc, int64_t HW, A ca, A sh, A cb, A cc) {
#pragma omp simd
  for (int64_t i = 0; i < HW; ++i) {
    const A xv = widen<A>(xc[i]);
    A dz = widen<A>(dc[i]);
    if constexpr (MASK == 1) dz = widen<A>(oc[i]) > 0 ? dz : A(0);
    if constexpr (MASK == 2) dz = std::fma(ca, xv, sh) > 0 ? dz : A(0);
    dxc[i] = narrow<T>(ca * dz + cb * xv + cc);
    if constexpr (DSKIP) dsc[i] = narrow<O>(dz);
  }
}

// dz at i: dout masked by the ReLU. With a residual the mask is the saved output's sign;
// without one it is recomputed from x with the forward's own arithmetic (fma(a, x, b) > 0).
template <typename T, typename O>
void backward_kernel(const O* dout, const T* x, const O* out, const typename Acc<T>::type* w,
                     const typename Acc<T>::type* b, const typename Acc<T>::type* mean_in,
                     const typename Acc<T>::type* rstd_in, T* dx, O* dskip, typename Acc<T>::type* dw_part,
                     typename Acc<T>::type* db_part, int64_t N, int64_t C, int64_t HW, int64_t G, bool relu) {
  using A = typename Acc<T>::type;
  const int64_t cg = C / G, len = cg * HW;
  at::parallel_for(0, N * G, grain_for(len), [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) {
      const int64_t n = task / G, g = task % G;
      const int64_t off = (n * C + g * cg) * HW;
      const A mean = mean_in[task], rstd = rstd_in[task];
      A gs = 0, gsx = 0;
      for (int64_t j = 0; j < cg; ++j) {
        const int64_t c = g * cg + j;
        const A a = rstd * w[c];
        const A sh = b[c] - mean * a;
        const T* xc = x + off + j * HW;
        const O* dc = dout + off + j * HW;
        const O* oc = out != nullptr ? out + off + j * HW : nullptr;
        A sdy = 0, sdyx = 0;
        if (!relu) {
#pragma omp simd reduction(+ : sdy, sdyx)
          for (int64_t i = 0; i < HW; ++i) {
            const A dz = widen<A>(dc[i]);
            sdy += dz;
            sdyx += dz * widen<A>(xc[i]);
          }
        } else if (oc != nullptr) {
#pragma omp simd reduction(+ : sdy, sdyx)
          for (int64_t i = 0; i < HW; ++i) {
            const A dz = widen<A>(oc[i]) > 0 ? widen<A>(dc[i]) : A(0);
            sdy += dz;
            sdyx += dz * widen<A>(xc[i]);
          }
        } else {
#pragma omp simd reduction(+ : sdy, sdyx)
          for (int64_t i = 0; i < HW; ++i) {
            const A xv = widen<A>(xc[i]);
            const A dz = std::fma(a, xv, sh) > 0 ? widen<A>(dc[i]) : A(0);
            sdy += dz;
            sdyx += dz * xv;
          }
        }
        channel_grads(sdy, sdyx, mean, rstd, w[c], dw_part + n * C + c, db_part + n * C + c, gs, gsx);
      }
      A cb, cc;
      group_coefs(gs, gsx, mean, rstd, len, cb, cc);
      for (int64_t j = 0; j < cg; ++j) {
        const int64_t c = g * cg + j;
        const A ca = rstd * w[c];
        const A sh = b[c] - mean * ca;
        const T* xc = x + off + j * HW;
        const O* dc = dout + off + j * HW;
        const O* oc = out != nullptr ? out + off + j * HW : nullptr;
        T* dxc = dx + off + j * HW;
        O* dsc = dskip != nullptr ? dskip + off + j * HW : nullptr;
        if (!relu) {
          if (dsc != nullptr) dx_row<0, true>(xc, dc, oc, dxc, dsc, HW, ca, sh, cb, cc);
          else dx_row<0, false>(xc, dc, oc, dxc, dsc, HW, ca, sh, cb, cc);
        } else if (oc != nullptr) {
          if (dsc != nullptr) dx_row<1, true>(xc, dc, oc, dxc, dsc, HW, ca, sh, cb, cc);
          else dx_row<1, false>(xc, dc, oc, dxc, dsc, HW, ca, sh, cb, cc);
        } else {
          if (dsc != nullptr) dx_row<2, true>(xc, dc, oc, dxc, dsc, HW, ca, sh, cb, cc);
          else dx_row<2, false>(xc, dc, oc, dxc, dsc, HW, ca, sh, cb, cc);
        }
      }
    }
  });
}

// ---- the stem: max_pool2d(relu(GroupNorm(x)), 3, 2, 1) ----
// Forward per (sample, group): the statistics, then per channel z = fma(a, x, b) into a
// scratch map, a separable first-max 3x3/2 pool over z (along rows, then down columns: the
// first maximum in row-major window order, as torch's max_pool2d picks it), y = max(m, 0),
// and the position of the maximum in the channel's map (int32) kept for backward. Backward:
// dz is dout at those positions where y > 0; its sums give the GroupNorm coefficients;
// dx = B*x + C everywhere, plus A*dz added at the positions (overlapping windows may pick
// one position twice, so that scatter is sequential).

// Row maxima: for k < count, the first maximum of z[c - 1], z[c], z[c + 1] with
// c = centre + 2k, and its position c - 1, c or c + 1.
template <typename A>
inline void row_max(const A* z, int32_t centre, A* hm, int32_t* hp, int64_t count) {
  const A* zl = z + centre - 1;  // window k is zl[2k], zl[2k + 1], zl[2k + 2]: strided loads, no gathers
#pragma omp simd
  for (int64_t k = 0; k < count; ++k) {
    const A z0 = zl[2 * k], z1 = zl[2 * k + 1], z2 = zl[2 * k + 2];
    A m = z0;
    int32_t off = 0;
    if (z1 > m) {
      m = z1;
      off = 1;
    }
    if (z2 > m) {
      m = z2;
      off = 2;
    }
    hm[k] = m;
    hp[k] = centre - 1 + 2 * static_cast<int32_t>(k) + off;
  }
}

// A window cut by the left or right edge: columns first .. last of row start (>= 1 of them).
template <typename A>
inline void edge_max(const A* z, int32_t first, int32_t last, A* hm, int32_t* hp) {
  A m = z[first];
  int32_t at = first;
  for (int32_t c = first + 1; c <= last; ++c) {
    if (z[c] > m) {
      m = z[c];
      at = c;
    }
  }
  *hm = m;
  *hp = at;
}

// One output row: the first maximum down `rows` (1-3) consecutive rows of the row maxima.
template <typename A>
inline void col_max(const A* hm, const int32_t* hp, int64_t rows, int64_t Wo, A* y, int32_t* pos) {
  const A *h0 = hm, *h1 = hm + Wo, *h2 = hm + 2 * Wo;
  const int32_t *p0 = hp, *p1 = hp + Wo, *p2 = hp + 2 * Wo;
  if (rows == 3) {
#pragma omp simd
    for (int64_t ox = 0; ox < Wo; ++ox) {
      A m = h0[ox];
      int32_t at = p0[ox];
      if (h1[ox] > m) {
        m = h1[ox];
        at = p1[ox];
      }
      if (h2[ox] > m) {
        m = h2[ox];
        at = p2[ox];
      }
      y[ox] = m < 0 ? A(0) : m;
      pos[ox] = at;
    }
  } else if (rows == 2) {
#pragma omp simd
    for (int64_t ox = 0; ox < Wo; ++ox) {
      A m = h0[ox];
      int32_t at = p0[ox];
      if (h1[ox] > m) {
        m = h1[ox];
        at = p1[ox];
      }
      y[ox] = m < 0 ? A(0) : m;
      pos[ox] = at;
    }
  } else {
#pragma omp simd
    for (int64_t ox = 0; ox < Wo; ++ox) {
      y[ox] = h0[ox] < 0 ? A(0) : h0[ox];
      pos[ox] = p0[ox];
    }
  }
}

template <typename T, typename A = typename Acc<T>::type>
void stem_forward_kernel(const T* x, A* y, int32_t* pos, const A* w, const A* b, A* mean_out, A* rstd_out, int64_t N,
                         int64_t C, int64_t H, int64_t W, int64_t G, double eps) {
  const int64_t Ho = (H - 1) / 2 + 1, Wo = (W - 1) / 2 + 1;  // kernel 3, stride 2, padding 1
  const int64_t cg = C / G, HW = H * W, len = cg * HW;
  at::parallel_for(0, N * G, grain_for(len), [&](int64_t begin, int64_t end) {
    std::vector<A> z(static_cast<size_t>(HW)), hm(static_cast<size_t>(H * Wo));
    std::vector<int32_t> hp(static_cast<size_t>(H * Wo));
    for (int64_t task = begin; task < end; ++task) {
      const int64_t n = task / G, g = task % G;
      const T* xp = x + (n * C + g * cg) * HW;
      A mean, rstd;
      group_stats(xp, len, eps, mean, rstd);
      mean_out[task] = mean;
      rstd_out[task] = rstd;
      for (int64_t j = 0; j < cg; ++j) {
        const int64_t c = g * cg + j;
        const A a = rstd * w[c], sh = b[c] - mean * a;
        const T* xc = xp + j * HW;
        A* zp = z.data();
#pragma omp simd
        for (int64_t i = 0; i < HW; ++i) zp[i] = std::fma(a, widen<A>(xc[i]), sh);
        // along the rows: window ox of row iy is columns 2ox-1 .. 2ox+1, column -1 padding
        const int32_t w32 = static_cast<int32_t>(W);
        if (W % 2 == 0 && W >= 2) {
          // even W: window t = iy*Wo + ox has its centre at flat index 2t, so one loop runs
          // over every row (window 0 of a row would read the row above: redone at the edge)
          row_max<A>(zp, 2, hm.data() + 1, hp.data() + 1, H * Wo - 1);
          for (int64_t iy = 0; iy < H; ++iy) {
            const int32_t r = static_cast<int32_t>(iy) * w32;
            edge_max<A>(zp, r, r + 1, hm.data() + iy * Wo, hp.data() + iy * Wo);
          }
        } else {
          for (int64_t iy = 0; iy < H; ++iy) {
            const int32_t r = static_cast<int32_t>(iy) * w32;
            A* hmr = hm.data() + iy * Wo;
            int32_t* hpr = hp.data() + iy * Wo;
            edge_max<A>(zp, r, r + std::min<int32_t>(1, w32 - 1), hmr, hpr);
            const int64_t inner = (W - 2) / 2 + 1;  // windows with 2ox + 1 <= W - 1
            if (inner > 1) row_max<A>(zp, r + 2, hmr + 1, hpr + 1, inner - 1);
            for (int64_t ox = std::max<int64_t>(inner, 1); ox < Wo; ++ox) {  // cut by the right edge
              const int32_t c0 = r + 2 * static_cast<int32_t>(ox) - 1;
              edge_max<A>(zp, c0, std::min<int32_t>(c0 + 2, r + w32 - 1), hmr + ox, hpr + ox);
            }
          }
        }
        // down the columns: output row oy takes rows 2oy-1 .. 2oy+1 (row -1 and row H padding)
        A* yc = y + (n * C + c) * Ho * Wo;
        int32_t* pc = pos + (n * C + c) * Ho * Wo;
        for (int64_t oy = 0; oy < Ho; ++oy) {
          const int64_t top = std::max<int64_t>(2 * oy - 1, 0), bottom = std::min<int64_t>(2 * oy + 1, H - 1);
          col_max<A>(hm.data() + top * Wo, hp.data() + top * Wo, bottom - top + 1, Wo, yc + oy * Wo, pc + oy * Wo);
        }
      }
    }
  });
}

template <typename T, typename A = typename Acc<T>::type>
void stem_backward_kernel(const A* dout, const T* x, const int32_t* pos, const A* w, const A* b, const A* mean_in,
                          const A* rstd_in, T* dx, A* dw_part, A* db_part, int64_t N, int64_t C, int64_t H, int64_t W,
                          int64_t G) {
  const int64_t Ho = (H - 1) / 2 + 1, Wo = (W - 1) / 2 + 1;
  const int64_t cg = C / G, HW = H * W, len = cg * HW, P = Ho * Wo;
  at::parallel_for(0, N * G, grain_for(len), [&](int64_t begin, int64_t end) {
    std::vector<A> dz(static_cast<size_t>(cg * P)), full(static_cast<size_t>(HW)), xs(static_cast<size_t>(P));
    for (int64_t task = begin; task < end; ++task) {
      const int64_t n = task / G, g = task % G;
      const A mean = mean_in[task], rstd = rstd_in[task];
      A gs = 0, gsx = 0;
      for (int64_t j = 0; j < cg; ++j) {
        const int64_t c = g * cg + j;
        const A a = rstd * w[c], sh = b[c] - mean * a;
        const T* xc = x + (n * C + c) * HW;
        const A* dc = dout + (n * C + c) * P;
        const int32_t* pc = pos + (n * C + c) * P;
        A* zc = dz.data() + j * P;
        A* xg = xs.data();
        for (int64_t o = 0; o < P; ++o) xg[o] = widen<A>(xc[pc[o]]);  // x at the maxima
        A sdy = 0, sdyx = 0;
#pragma omp simd reduction(+ : sdy, sdyx)
        for (int64_t o = 0; o < P; ++o) {
          const A d = std::fma(a, xg[o], sh) > 0 ? dc[o] : A(0);  // the ReLU: y > 0 at the maximum
          zc[o] = d;
          sdy += d;
          sdyx += d * xg[o];
        }
        channel_grads(sdy, sdyx, mean, rstd, w[c], dw_part + n * C + c, db_part + n * C + c, gs, gsx);
      }
      A cb, cc;
      group_coefs(gs, gsx, mean, rstd, len, cb, cc);
      for (int64_t j = 0; j < cg; ++j) {
        const int64_t c = g * cg + j;
        const A ca = rstd * w[c];
        const T* xc = x + (n * C + c) * HW;
        T* dxc = dx + (n * C + c) * HW;
        const int32_t* pc = pos + (n * C + c) * P;
        const A* zc = dz.data() + j * P;
        // dx in A, then once into T (a no-op copy avoided for float maps)
        A* fp = std::is_same_v<T, A> ? reinterpret_cast<A*>(dxc) : full.data();
#pragma omp simd
        for (int64_t i = 0; i < HW; ++i) fp[i] = cb * widen<A>(xc[i]) + cc;
        for (int64_t o = 0; o < P; ++o) fp[pc[o]] += ca * zc[o];
        if constexpr (!std::is_same_v<T, A>) {
#pragma omp simd
          for (int64_t i = 0; i < HW; ++i) dxc[i] = narrow<T>(fp[i]);
        }
      }
    }
  });
}

// ---- channels-last (NHWC) maps ----
// The same maths with one task per sample: its h*w*c values (tens to a few hundred KB at our
// sizes) stay in L2 across the passes, and every inner loop runs over the c channels of one
// pixel, which are contiguous. Per-channel sums first, then per group; a convolution fed
// channels-last maps (the frames arrive NHWC) writes channels-last, so keeping that layout
// saves a transposing copy of every map before and after each kernel.

// Per-channel sums over the sample's hw pixels: s[c] = sum x (pass 1), then, about each
// group's mean, q[c] = sum (x - mean)^2 (pass 2); the group's mean and 1/sqrt(var + eps).
template <typename T, typename A>
inline void nhwc_stats(const T* xn, int64_t HW, int64_t C, int64_t G, double eps, A* s, A* mc, A* mean, A* rstd) {
  const int64_t cg = C / G;
  const A len = static_cast<A>(cg * HW);
  for (int64_t c = 0; c < C; ++c) s[c] = 0;
  for (int64_t p = 0; p < HW; ++p) {
    const T* xp = xn + p * C;
#pragma omp simd
    for (int64_t c = 0; c < C; ++c) s[c] += widen<A>(xp[c]);
  }
  for (int64_t g = 0; g < G; ++g) {
    A t = 0;
    for (int64_t j = 0; j < cg; ++j) t += s[g * cg + j];
    mean[g] = t / len;
    for (int64_t j = 0; j < cg; ++j) mc[g * cg + j] = mean[g];
  }
  for (int64_t c = 0; c < C; ++c) s[c] = 0;
  for (int64_t p = 0; p < HW; ++p) {
    const T* xp = xn + p * C;
#pragma omp simd
    for (int64_t c = 0; c < C; ++c) {
      const A d = widen<A>(xp[c]) - mc[c];
      s[c] += d * d;
    }
  }
  for (int64_t g = 0; g < G; ++g) {
    A t = 0;
    for (int64_t j = 0; j < cg; ++j) t += s[g * cg + j];
    rstd[g] = A(1) / std::sqrt(t / len + static_cast<A>(eps));
  }
}

// Per channel: a = rstd*gamma, sh = beta - mean*a.
template <typename A>
inline void nhwc_affine(const A* w, const A* b, const A* mean, const A* rstd, int64_t C, int64_t G, A* a, A* sh) {
  const int64_t cg = C / G;
  for (int64_t c = 0; c < C; ++c) {
    const int64_t g = c / cg;
    a[c] = rstd[g] * w[c];
    sh[c] = b[c] - mean[g] * a[c];
  }
}

template <typename T, typename O>
void forward_kernel_nhwc(const T* x, const O* skip, O* y, const typename Acc<T>::type* w,
                         const typename Acc<T>::type* b, typename Acc<T>::type* mean_out,
                         typename Acc<T>::type* rstd_out, int64_t N, int64_t C, int64_t HW, int64_t G, double eps,
                         bool relu) {
  using A = typename Acc<T>::type;
  at::parallel_for(0, N, grain_for(C * HW), [&](int64_t begin, int64_t end) {
    std::vector<A> buf(static_cast<size_t>(4 * C));
    A *s = buf.data(), *mc = s + C, *a = mc + C, *sh = a + C;
    for (int64_t n = begin; n < end; ++n) {
      const T* xn = x + n * HW * C;
      A* mean = mean_out + n * G;
      A* rstd = rstd_out + n * G;
      nhwc_stats(xn, HW, C, G, eps, s, mc, mean, rstd);
      nhwc_affine(w, b, mean, rstd, C, G, a, sh);
      O* yn = y + n * HW * C;
      const O* sn = skip != nullptr ? skip + n * HW * C : nullptr;
      for (int64_t p = 0; p < HW; ++p) {
        const T* xp = xn + p * C;
        O* yp = yn + p * C;
        if (sn != nullptr) {
          const O* sp = sn + p * C;
#pragma omp simd
          for (int64_t c = 0; c < C; ++c) {
            A v = std::fma(a[c], widen<A>(xp[c]), sh[c]) + widen<A>(sp[c]);
            if (relu) v = v < 0 ? A(0) : v;
            yp[c] = narrow<O>(v);
          }
        } else {
#pragma omp simd
          for (int64_t c = 0; c < C; ++c) {
            A v = std::fma(a[c], widen<A>(xp[c]), sh[c]);
            if (relu) v = v < 0 ? A(0) : v;
            yp[c] = narrow<O>(v);
          }
        }
      }
    }
  });
}

// From one sample's per-channel sums of dz and dz*x: its dgamma and dbeta parts (dw, db) and
// the group coefficients of dx = A*dz + B*x + C spread over the channels (cbc = B, ccc = C).
template <typename A>
inline void nhwc_grad_coefs(const A* sdy, const A* sdyx, const A* w, const A* mean, const A* rstd, int64_t HW,
                            int64_t C, int64_t G, A* dw, A* db, A* cbc, A* ccc) {
  const int64_t cg = C / G;
  for (int64_t g = 0; g < G; ++g) {
    A gs = 0, gsx = 0, cb, cc;
    for (int64_t j = 0; j < cg; ++j) {
      const int64_t c = g * cg + j;
      channel_grads(sdy[c], sdyx[c], mean[g], rstd[g], w[c], dw + c, db + c, gs, gsx);
    }
    group_coefs(gs, gsx, mean[g], rstd[g], cg * HW, cb, cc);
    for (int64_t j = 0; j < cg; ++j) {
      cbc[g * cg + j] = cb;
      ccc[g * cg + j] = cc;
    }
  }
}

// One pixel's dz (dout masked as dx_row's MASK says), its sums, and, with WRITE, dx and dskip.
template <int MASK, bool WRITE, bool DSKIP, typename T, typename O, typename A>
inline void nhwc_pixel(const T* xp, const O* dp, const O* op, T* dxp, O* dsp, int64_t C, const A* a, const A* sh,
                       const A* cbc, const A* ccc, A* sdy, A* sdyx) {
#pragma omp simd
  for (int64_t c = 0; c < C; ++c) {
    const A xv = widen<A>(xp[c]);
    A dz = widen<A>(dp[c]);
    if constexpr (MASK == 1) dz = widen<A>(op[c]) > 0 ? dz : A(0);
    if constexpr (MASK == 2) dz = std::fma(a[c], xv, sh[c]) > 0 ? dz : A(0);
    if constexpr (WRITE) {
      dxp[c] = narrow<T>(a[c] * dz + cbc[c] * xv + ccc[c]);
      if constexpr (DSKIP) dsp[c] = narrow<O>(dz);
    } else {
      sdy[c] += dz;
      sdyx[c] += dz * xv;
    }
  }
}

template <int MASK, bool DSKIP, typename T, typename O, typename A>
void nhwc_backward_sample(const T* xn, const O* dn, const O* on, T* dxn, O* dsn, const A* w, const A* a, const A* sh,
                          const A* mean, const A* rstd, A* sdy, A* sdyx, A* cbc, A* ccc, A* dw, A* db, int64_t HW,
                          int64_t C, int64_t G) {
  for (int64_t c = 0; c < C; ++c) sdy[c] = sdyx[c] = 0;
  for (int64_t p = 0; p < HW; ++p)
    nhwc_pixel<MASK, false, false>(xn + p * C, dn + p * C, on != nullptr ? on + p * C : nullptr, (T*)nullptr,
                                   (O*)nullptr, C, a, sh, cbc, ccc, sdy, sdyx);
  nhwc_grad_coefs(sdy, sdyx, w, mean, rstd, HW, C, G, dw, db, cbc, ccc);
  for (int64_t p = 0; p < HW; ++p)
    nhwc_pixel<MASK, true, DSKIP>(xn + p * C, dn + p * C, on != nullptr ? on + p * C : nullptr, dxn + p * C,
                                  DSKIP ? dsn + p * C : nullptr, C, a, sh, cbc, ccc, sdy, sdyx);
}

template <typename T, typename O>
void backward_kernel_nhwc(const O* dout, const T* x, const O* out, const typename Acc<T>::type* w,
                          const typename Acc<T>::type* b, const typename Acc<T>::type* mean_in,
                          const typename Acc<T>::type* rstd_in, T* dx, O* dskip, typename Acc<T>::type* dw_part,
                          typename Acc<T>::type* db_part, int64_t N, int64_t C, int64_t HW, int64_t G, bool relu) {
  using A = typename Acc<T>::type;
  at::parallel_for(0, N, grain_for(C * HW), [&](int64_t begin, int64_t end) {
    std::vector<A> buf(static_cast<size_t>(6 * C));
    A *a = buf.data(), *sh = a + C, *sdy = sh + C, *sdyx = sdy + C, *cbc = sdyx + C, *ccc = cbc + C;
    for (int64_t n = begin; n < end; ++n) {
      const A *mean = mean_in + n * G, *rstd = rstd_in + n * G;
      nhwc_affine(w, b, mean, rstd, C, G, a, sh);
      const int64_t off = n * HW * C;
      const T* xn = x + off;
      const O* dn = dout + off;
      const O* on = out != nullptr ? out + off : nullptr;
      T* dxn = dx + off;
      O* dsn = dskip != nullptr ? dskip + off : nullptr;
      A *dw = dw_part + n * C, *db = db_part + n * C;
#define MONOLIFT_NHWC_BWD(MASK)                                                                                  \
  if (dsn != nullptr)                                                                                            \
    nhwc_backward_sample<MASK, true>(xn, dn, on, dxn, dsn, w, a, sh, mean, rstd, sdy, sdyx, cbc, ccc, dw, db, HW, C, \
                                     G);                                                                         \
  else                                                                                                           \
    nhwc_backward_sample<MASK, false>(xn, dn, on, dxn, dsn, w, a, sh, mean, rstd, sdy, sdyx, cbc, ccc, dw, db, HW,  \
                                      C, G);
      if (!relu) {
        MONOLIFT_NHWC_BWD(0)
      } else if (on != nullptr) {
        MONOLIFT_NHWC_BWD(1)
      } else {
        MONOLIFT_NHWC_BWD(2)
      }
#undef MONOLIFT_NHWC_BWD
    }
  });
}

// The stem on NHWC maps, per sample: the statistics, z = fma(a, x, b) for every pixel into a
// scratch map, the first maximum along each row's windows, then down the columns (the same
// separable order as the NCHW kernel, so the same ties win), all vectorised over channels;
// y and the maxima's positions (iy*W + ix in the channel's map) in NHWC order.
template <typename T, typename A = typename Acc<T>::type>
void stem_forward_kernel_nhwc(const T* x, A* y, int32_t* pos, const A* w, const A* b, A* mean_out, A* rstd_out,
                              int64_t N, int64_t C, int64_t H, int64_t W, int64_t G, double eps) {
  const int64_t Ho = (H - 1) / 2 + 1, Wo = (W - 1) / 2 + 1, HW = H * W;
  at::parallel_for(0, N, grain_for(C * HW), [&](int64_t begin, int64_t end) {
    std::vector<A> buf(static_cast<size_t>(4 * C)), z(static_cast<size_t>(HW * C)), hm(static_cast<size_t>(H * Wo * C));
    std::vector<int32_t> hp(static_cast<size_t>(H * Wo * C));
    A *s = buf.data(), *mc = s + C, *a = mc + C, *sh = a + C;
    for (int64_t n = begin; n < end; ++n) {
      const T* xn = x + n * HW * C;
      A *mean = mean_out + n * G, *rstd = rstd_out + n * G;
      nhwc_stats(xn, HW, C, G, eps, s, mc, mean, rstd);
      nhwc_affine(w, b, mean, rstd, C, G, a, sh);
      A* zp = z.data();
      for (int64_t p = 0; p < HW; ++p) {
#pragma omp simd
        for (int64_t c = 0; c < C; ++c) zp[p * C + c] = std::fma(a[c], widen<A>(xn[p * C + c]), sh[c]);
      }
      for (int64_t iy = 0; iy < H; ++iy) {  // along the rows: window ox is columns 2ox-1 .. 2ox+1
        for (int64_t ox = 0; ox < Wo; ++ox) {
          const int64_t first = std::max<int64_t>(2 * ox - 1, 0), last = std::min<int64_t>(2 * ox + 1, W - 1);
          A* m = hm.data() + (iy * Wo + ox) * C;
          int32_t* at = hp.data() + (iy * Wo + ox) * C;
          const A* z0 = zp + (iy * W + first) * C;
          const int32_t p0 = static_cast<int32_t>(iy * W + first);
#pragma omp simd
          for (int64_t c = 0; c < C; ++c) {
            m[c] = z0[c];
            at[c] = p0;
          }
          for (int64_t ix = first + 1; ix <= last; ++ix) {
            const A* zc = zp + (iy * W + ix) * C;
            const int32_t pc = static_cast<int32_t>(iy * W + ix);
#pragma omp simd
            for (int64_t c = 0; c < C; ++c) {
              if (zc[c] > m[c]) {
                m[c] = zc[c];
                at[c] = pc;
              }
            }
          }
        }
      }
      A* yn = y + n * Ho * Wo * C;
      int32_t* pn = pos + n * Ho * Wo * C;
      for (int64_t oy = 0; oy < Ho; ++oy) {  // down the columns: rows 2oy-1 .. 2oy+1
        const int64_t top = std::max<int64_t>(2 * oy - 1, 0), bottom = std::min<int64_t>(2 * oy + 1, H - 1);
        for (int64_t ox = 0; ox < Wo; ++ox) {
          A* yo = yn + (oy * Wo + ox) * C;
          int32_t* po = pn + (oy * Wo + ox) * C;
          const A* m0 = hm.data() + (top * Wo + ox) * C;
          const int32_t* a0 = hp.data() + (top * Wo + ox) * C;
#pragma omp simd
          for (int64_t c = 0; c < C; ++c) {
            yo[c] = m0[c];
            po[c] = a0[c];
          }
          for (int64_t iy = top + 1; iy <= bottom; ++iy) {
            const A* mr = hm.data() + (iy * Wo + ox) * C;
            const int32_t* ar = hp.data() + (iy * Wo + ox) * C;
#pragma omp simd
            for (int64_t c = 0; c < C; ++c) {
              if (mr[c] > yo[c]) {
                yo[c] = mr[c];
                po[c] = ar[c];
              }
            }
          }
#pragma omp simd
          for (int64_t c = 0; c < C; ++c) yo[c] = yo[c] < 0 ? A(0) : yo[c];
        }
      }
    }
  });
}

template <typename T, typename A = typename Acc<T>::type>
void stem_backward_kernel_nhwc(const A* dout, const T* x, const int32_t* pos, const A* w, const A* b, const A* mean_in,
                               const A* rstd_in, T* dx, A* dw_part, A* db_part, int64_t N, int64_t C, int64_t H,
                               int64_t W, int64_t G) {
  const int64_t Ho = (H - 1) / 2 + 1, Wo = (W - 1) / 2 + 1, HW = H * W, P = Ho * Wo;
  at::parallel_for(0, N, grain_for(C * HW), [&](int64_t begin, int64_t end) {
    std::vector<A> buf(static_cast<size_t>(6 * C)), dz(static_cast<size_t>(P * C)), full(static_cast<size_t>(HW * C));
    A *a = buf.data(), *sh = a + C, *sdy = sh + C, *sdyx = sdy + C, *cbc = sdyx + C, *ccc = cbc + C;
    for (int64_t n = begin; n < end; ++n) {
      const A *mean = mean_in + n * G, *rstd = rstd_in + n * G;
      nhwc_affine(w, b, mean, rstd, C, G, a, sh);
      const T* xn = x + n * HW * C;
      const A* dn = dout + n * P * C;
      const int32_t* pn = pos + n * P * C;
      for (int64_t c = 0; c < C; ++c) sdy[c] = sdyx[c] = 0;
      for (int64_t o = 0; o < P; ++o) {
        A* zo = dz.data() + o * C;
#pragma omp simd
        for (int64_t c = 0; c < C; ++c) {
          const A xv = widen<A>(xn[static_cast<int64_t>(pn[o * C + c]) * C + c]);  // x at the maximum
          const A d = std::fma(a[c], xv, sh[c]) > 0 ? dn[o * C + c] : A(0);  // the ReLU: y > 0 there
          zo[c] = d;
          sdy[c] += d;
          sdyx[c] += d * xv;
        }
      }
      A* dw = dw_part + n * C;
      A* db = db_part + n * C;
      nhwc_grad_coefs(sdy, sdyx, w, mean, rstd, HW, C, G, dw, db, cbc, ccc);
      T* dxn = dx + n * HW * C;
      A* fp = std::is_same_v<T, A> ? reinterpret_cast<A*>(dxn) : full.data();
      for (int64_t p = 0; p < HW; ++p) {
#pragma omp simd
        for (int64_t c = 0; c < C; ++c) fp[p * C + c] = cbc[c] * widen<A>(xn[p * C + c]) + ccc[c];
      }
      for (int64_t o = 0; o < P; ++o) {  // sequential: overlapping windows may pick one position twice
        const A* zo = dz.data() + o * C;
        const int32_t* po = pn + o * C;
        for (int64_t c = 0; c < C; ++c) fp[static_cast<int64_t>(po[c]) * C + c] += a[c] * zo[c];
      }
      if constexpr (!std::is_same_v<T, A>) {
        for (int64_t p = 0; p < HW; ++p) {
#pragma omp simd
          for (int64_t c = 0; c < C; ++c) dxn[p * C + c] = narrow<T>(fp[p * C + c]);
        }
      }
    }
  });
}

void check_map(const at::Tensor& t, const char* what) {
  TORCH_CHECK(t.device().is_cpu(), what, " must be on the CPU");
  TORCH_CHECK(t.dim() == 4, what, " must be [N, C, H, W], got ", t.sizes());
  TORCH_CHECK(t.is_contiguous() || t.is_contiguous(at::MemoryFormat::ChannelsLast),
              what, " must be contiguous, NCHW or channels-last (NHWC)");
}

// Whether x takes the NHWC kernels: channels-last and not also NCHW-contiguous (a map with one
// channel, or of 1x1 pixels, is both, and the same memory either way).
bool is_nhwc(const at::Tensor& x) { return !x.is_contiguous() && x.is_contiguous(at::MemoryFormat::ChannelsLast); }

at::MemoryFormat format_of(bool nhwc) { return nhwc ? at::MemoryFormat::ChannelsLast : at::MemoryFormat::Contiguous; }

at::ScalarType acc_of(at::ScalarType t) { return t == at::kDouble ? at::kDouble : at::kFloat; }

#define MONOLIFT_DISPATCH_PAIR(T_TYPE, O_TYPE, ...)                                           \
  if (T_TYPE == at::kFloat && O_TYPE == at::kFloat) {                                         \
    using T = float;                                                                          \
    using O = float;                                                                          \
    __VA_ARGS__();                                                                            \
  } else if (T_TYPE == at::kDouble && O_TYPE == at::kDouble) {                                \
    using T = double;                                                                         \
    using O = double;                                                                         \
    __VA_ARGS__();                                                                            \
  } else if (T_TYPE == at::kBFloat16 && O_TYPE == at::kBFloat16) {                            \
    using T = c10::BFloat16;                                                                  \
    using O = c10::BFloat16;                                                                  \
    __VA_ARGS__();                                                                            \
  } else if (T_TYPE == at::kBFloat16 && O_TYPE == at::kFloat) {                               \
    using T = c10::BFloat16;                                                                  \
    using O = float;                                                                          \
    __VA_ARGS__();                                                                            \
  } else {                                                                                    \
    TORCH_CHECK(false, "group_norm kernel: input ", T_TYPE, " with output ", O_TYPE,          \
                " is not built (float/float, double/double, bfloat16/bfloat16, bfloat16/float)"); \
  }

// Returns (y, mean [N, G], rstd [N, G]).
std::vector<at::Tensor> forward(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias,
                                const c10::optional<at::Tensor>& skip, int64_t groups, double eps, bool relu,
                                at::ScalarType out_dtype) {
  check_map(x, "x");
  const int64_t N = x.size(0), C = x.size(1), HW = x.size(2) * x.size(3);
  TORCH_CHECK(groups > 0 && C % groups == 0, "channels (", C, ") must divide into ", groups, " groups");
  const auto acc = acc_of(x.scalar_type());
  at::Tensor w = weight.to(acc).contiguous(), b = bias.to(acc).contiguous();
  TORCH_CHECK(w.numel() == C && b.numel() == C, "weight and bias must have ", C, " values");
  const bool nhwc = is_nhwc(x);
  at::Tensor y = at::empty(x.sizes(), x.options().dtype(out_dtype), format_of(nhwc));
  at::Tensor mean = at::empty({N, groups}, x.options().dtype(acc));
  at::Tensor rstd = at::empty({N, groups}, x.options().dtype(acc));
  const bool has_skip = skip.has_value() && skip->defined();
  if (has_skip) {
    check_map(*skip, "skip");
    TORCH_CHECK(skip->sizes() == x.sizes(), "skip must have x's shape");
    TORCH_CHECK(skip->scalar_type() == out_dtype, "skip must have the output's dtype");
    TORCH_CHECK(skip->is_contiguous(format_of(nhwc)), "skip must have x's memory layout");
  }
  MONOLIFT_DISPATCH_PAIR(x.scalar_type(), out_dtype, [&] {
    using A = typename Acc<T>::type;
    (nhwc ? forward_kernel_nhwc<T, O> : forward_kernel<T, O>)(x.data_ptr<T>(), has_skip ? skip->data_ptr<O>() : nullptr, y.data_ptr<O>(),
                         w.data_ptr<A>(), b.data_ptr<A>(), mean.data_ptr<A>(), rstd.data_ptr<A>(), N, C, HW,
                         groups, eps, relu);
  });
  return {y, mean, rstd};
}

// Returns (dx, dweight [C], dbias [C], dskip or an undefined tensor). `out` (the forward's
// output) is needed only with relu and a skip.
std::vector<at::Tensor> backward(const at::Tensor& dout_in, const at::Tensor& x, const at::Tensor& weight,
                                 const at::Tensor& bias, const at::Tensor& mean, const at::Tensor& rstd,
                                 const c10::optional<at::Tensor>& out, int64_t groups, bool relu, bool want_dskip) {
  check_map(x, "x");
  const bool nhwc = is_nhwc(x);
  at::Tensor dout = dout_in.contiguous(format_of(nhwc));
  const int64_t N = x.size(0), C = x.size(1), HW = x.size(2) * x.size(3);
  const auto acc = acc_of(x.scalar_type());
  at::Tensor w = weight.to(acc).contiguous(), b = bias.to(acc).contiguous();
  TORCH_CHECK(dout.sizes() == x.sizes(), "the gradient must have x's shape");
  const bool has_out = out.has_value() && out->defined();
  if (has_out)
    TORCH_CHECK(out->scalar_type() == dout.scalar_type() && out->is_contiguous(format_of(nhwc)),
                "out: dout's dtype, x's layout");
  at::Tensor dx = at::empty(x.sizes(), x.options(), format_of(nhwc));
  at::Tensor dskip = want_dskip ? at::empty(x.sizes(), dout.options(), format_of(nhwc)) : at::Tensor();
  at::Tensor dw = at::empty({N, C}, x.options().dtype(acc));
  at::Tensor db = at::empty({N, C}, x.options().dtype(acc));
  MONOLIFT_DISPATCH_PAIR(x.scalar_type(), dout.scalar_type(), [&] {
    using A = typename Acc<T>::type;
    (nhwc ? backward_kernel_nhwc<T, O> : backward_kernel<T, O>)(dout.data_ptr<O>(), x.data_ptr<T>(), has_out ? out->data_ptr<O>() : nullptr,
                          w.data_ptr<A>(), b.data_ptr<A>(), mean.contiguous().data_ptr<A>(),
                          rstd.contiguous().data_ptr<A>(), dx.data_ptr<T>(), want_dskip ? dskip.data_ptr<O>() : nullptr,
                          dw.data_ptr<A>(), db.data_ptr<A>(), N, C, HW, groups, relu);
  });
  return {dx, dw.sum(0), db.sum(0), dskip};
}


// Returns (y [N, C, Ho, Wo] in float (double for double x), the maxima's positions in each
// channel's map [N, C, Ho, Wo] int32, mean, rstd).
std::vector<at::Tensor> stem_forward(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias,
                                     int64_t groups, double eps) {
  check_map(x, "x");
  const int64_t N = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  TORCH_CHECK(groups > 0 && C % groups == 0, "channels (", C, ") must divide into ", groups, " groups");
  TORCH_CHECK(H >= 1 && W >= 1, "an empty map");
  const int64_t Ho = (H - 1) / 2 + 1, Wo = (W - 1) / 2 + 1;
  const auto acc = acc_of(x.scalar_type());
  at::Tensor w = weight.to(acc).contiguous(), b = bias.to(acc).contiguous();
  TORCH_CHECK(w.numel() == C && b.numel() == C, "weight and bias must have ", C, " values");
  const bool nhwc = is_nhwc(x);
  at::Tensor y = at::empty({N, C, Ho, Wo}, x.options().dtype(acc), format_of(nhwc));
  at::Tensor arg = at::empty({N, C, Ho, Wo}, x.options().dtype(at::kInt), format_of(nhwc));
  at::Tensor mean = at::empty({N, groups}, x.options().dtype(acc));
  at::Tensor rstd = at::empty({N, groups}, x.options().dtype(acc));
  auto run = [&](auto tag) {
    using T = decltype(tag);
    using A = typename Acc<T>::type;
    (nhwc ? stem_forward_kernel_nhwc<T, A> : stem_forward_kernel<T, A>)(x.data_ptr<T>(), y.data_ptr<A>(), arg.data_ptr<int32_t>(), w.data_ptr<A>(), b.data_ptr<A>(),
                           mean.data_ptr<A>(), rstd.data_ptr<A>(), N, C, H, W, groups, eps);
  };
  if (x.scalar_type() == at::kFloat) run(float{});
  else if (x.scalar_type() == at::kDouble) run(double{});
  else if (x.scalar_type() == at::kBFloat16) run(c10::BFloat16{});
  else TORCH_CHECK(false, "stem kernel: x must be float, double or bfloat16, got ", x.scalar_type());
  return {y, arg, mean, rstd};
}

// Returns (dx, dweight [C], dbias [C]).
std::vector<at::Tensor> stem_backward(const at::Tensor& dout_in, const at::Tensor& x, const at::Tensor& arg,
                                      const at::Tensor& weight, const at::Tensor& bias, const at::Tensor& mean_in,
                                      const at::Tensor& rstd_in, int64_t groups) {
  check_map(x, "x");
  const int64_t N = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  const auto acc = acc_of(x.scalar_type());
  const bool nhwc = is_nhwc(x);
  at::Tensor dout = dout_in.to(acc).contiguous(format_of(nhwc));
  at::Tensor w = weight.to(acc).contiguous(), b = bias.to(acc).contiguous();
  at::Tensor mean = mean_in.contiguous(), rstd = rstd_in.contiguous();
  TORCH_CHECK(dout.sizes() == arg.sizes() && arg.is_contiguous(format_of(nhwc)) && arg.scalar_type() == at::kInt,
              "the gradient and the positions must have the pooled shape, in x's layout");
  at::Tensor dx = at::empty(x.sizes(), x.options(), format_of(nhwc));
  at::Tensor dw = at::empty({N, C}, x.options().dtype(acc));
  at::Tensor db = at::empty({N, C}, x.options().dtype(acc));
  auto run = [&](auto tag) {
    using T = decltype(tag);
    using A = typename Acc<T>::type;
    (nhwc ? stem_backward_kernel_nhwc<T, A> : stem_backward_kernel<T, A>)(dout.data_ptr<A>(), x.data_ptr<T>(), arg.data_ptr<int32_t>(), w.data_ptr<A>(),
                            b.data_ptr<A>(), mean.data_ptr<A>(), rstd.data_ptr<A>(), dx.data_ptr<T>(), dw.data_ptr<A>(),
                            db.data_ptr<A>(), N, C, H, W, groups);
  };
  if (x.scalar_type() == at::kFloat) run(float{});
  else if (x.scalar_type() == at::kDouble) run(double{});
  else if (x.scalar_type() == at::kBFloat16) run(c10::BFloat16{});
  else TORCH_CHECK(false, "stem kernel: x must be float, double or bfloat16, got ", x.scalar_type());
  return {dx, dw.sum(0), db.sum(0)};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "GroupNorm (+ skip) (+ ReLU) forward: (y, mean, rstd)");
  m.def("backward", &backward, "GroupNorm (+ skip) (+ ReLU) backward: (dx, dweight, dbias, dskip)");
  m.def("stem_forward", &stem_forward, "max_pool2d(relu(GroupNorm(x)), 3, 2, 1) forward: (y, arg, mean, rstd)");
  m.def("stem_backward", &stem_backward, "the stem's backward: (dx, dweight, dbias)");
}
