// Training-only CPU kernels: GroupNorm, optionally + a residual and + ReLU, forward and
// backward, on NCHW-contiguous maps (see monolift_train/norm_kernel.py for why and how).
//
// One task per (sample, group): its c/G channels are one contiguous run of c/G*h*w values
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
      A s = 0;
#pragma omp simd reduction(+ : s)
      for (int64_t i = 0; i < len; ++i) s += widen<A>(xp[i]);
      const A mean = s / static_cast<A>(len);
      A q = 0;
#pragma omp simd reduction(+ : q)
      for (int64_t i = 0; i < len; ++i) {
        const A d = widen<A>(xp[i]) - mean;
        q += d * d;
      }
      const A rstd = static_cast<A>(1) / std::sqrt(q / static_cast<A>(len) + static_cast<A>(eps));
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
        const A sdyxh = (sdyx - mean * sdy) * rstd;  // sum of dz * x_hat over the channel
        dw_part[n * C + c] = sdyxh;
        db_part[n * C + c] = sdy;
        gs += sdy * w[c];
        gsx += sdyxh * w[c];
      }
      const A m = static_cast<A>(len);
      const A cb = -rstd * rstd * gsx / m;
      const A cc = -rstd * gs / m - cb * mean;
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

void check_map(const at::Tensor& t, const char* what) {
  TORCH_CHECK(t.device().is_cpu(), what, " must be on the CPU");
  TORCH_CHECK(t.dim() == 4, what, " must be [N, C, H, W], got ", t.sizes());
  TORCH_CHECK(t.is_contiguous(), what, " must be contiguous (NCHW)");
}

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
  at::Tensor y = at::empty(x.sizes(), x.options().dtype(out_dtype));
  at::Tensor mean = at::empty({N, groups}, x.options().dtype(acc));
  at::Tensor rstd = at::empty({N, groups}, x.options().dtype(acc));
  const bool has_skip = skip.has_value() && skip->defined();
  if (has_skip) {
    check_map(*skip, "skip");
    TORCH_CHECK(skip->sizes() == x.sizes(), "skip must have x's shape");
    TORCH_CHECK(skip->scalar_type() == out_dtype, "skip must have the output's dtype");
  }
  MONOLIFT_DISPATCH_PAIR(x.scalar_type(), out_dtype, [&] {
    using A = typename Acc<T>::type;
    forward_kernel<T, O>(x.data_ptr<T>(), has_skip ? skip->data_ptr<O>() : nullptr, y.data_ptr<O>(),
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
  at::Tensor dout = dout_in.contiguous();
  const int64_t N = x.size(0), C = x.size(1), HW = x.size(2) * x.size(3);
  const auto acc = acc_of(x.scalar_type());
  at::Tensor w = weight.to(acc).contiguous(), b = bias.to(acc).contiguous();
  TORCH_CHECK(dout.sizes() == x.sizes(), "the gradient must have x's shape");
  const bool has_out = out.has_value() && out->defined();
  if (has_out) TORCH_CHECK(out->scalar_type() == dout.scalar_type() && out->is_contiguous(), "out: dout's dtype, contiguous");
  at::Tensor dx = at::empty(x.sizes(), x.options());
  at::Tensor dskip = want_dskip ? at::empty(x.sizes(), dout.options()) : at::Tensor();
  at::Tensor dw = at::empty({N, C}, x.options().dtype(acc));
  at::Tensor db = at::empty({N, C}, x.options().dtype(acc));
  MONOLIFT_DISPATCH_PAIR(x.scalar_type(), dout.scalar_type(), [&] {
    using A = typename Acc<T>::type;
    backward_kernel<T, O>(dout.data_ptr<O>(), x.data_ptr<T>(), has_out ? out->data_ptr<O>() : nullptr,
                          w.data_ptr<A>(), b.data_ptr<A>(), mean.contiguous().data_ptr<A>(),
                          rstd.contiguous().data_ptr<A>(), dx.data_ptr<T>(), want_dskip ? dskip.data_ptr<O>() : nullptr,
                          dw.data_ptr<A>(), db.data_ptr<A>(), N, C, HW, groups, relu);
  });
  return {dx, dw.sum(0), db.sum(0), dskip};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "GroupNorm (+ skip) (+ ReLU) forward: (y, mean, rstd)");
  m.def("backward", &backward, "GroupNorm (+ skip) (+ ReLU) backward: (dx, dweight, dbias, dskip)");
}
