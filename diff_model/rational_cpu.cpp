// Fused CPU kernels of the rational KAN activation
//   phi(x) = SiLU(x) + w_g * P(x) / sqrt(1 + Q(x)^2),  P = sum_i a_gi x^i,  Q = sum_j b_gj x^j (j >= 1)
// x is (rows, C) contiguous; channel c belongs to group g = c / (C / G).
// The coefficients are expanded to per-channel tables so that the inner loop runs over
// the C contiguous channels of a row with no branches: the compiler vectorises it.
// backward: one pass writing grad_x and accumulating the coefficient gradients per
// channel and per thread (no cross-iteration reduction), reduced to groups at the end.
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

// exp(x) for float: range reduction x = n ln2 + r and a degree-6 polynomial on r
// (Cephes' coefficients); about 1 ulp, branch-free so that it vectorises.
inline float exp_poly(float x) {
  x = x < -87.0f ? -87.0f : (x > 88.0f ? 88.0f : x);
  const float n = std::floor(x * 1.44269504088896341f + 0.5f);
  const float r = x - n * 0.693359375f + n * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return p * scale;
}
inline double exp_poly(double x) { return std::exp(x); }

template <typename T>
std::vector<T> expand(const T* coef, int64_t G, int K, int64_t C) {
  // table[k * C + c] = coef[g(c), k]
  std::vector<T> t(K * C);
  const int64_t cpg = C / G;
  for (int k = 0; k < K; ++k)
    for (int64_t c = 0; c < C; ++c) t[k * C + c] = coef[(c / cpg) * K + k];
  return t;
}

// M1, N > 0: compile-time polynomial degrees (the inner loops unroll and the channel
// loop vectorises); 0: the runtime degrees m1_rt, n_rt. The row loops live in plain
// functions with restrict-qualified arguments (not in the lambdas, whose captured
// pointers the compiler must otherwise reload after every store).
template <typename T, int M1, int N>
void forward_rows(const T* __restrict__ x, const T* __restrict__ Ap, const T* __restrict__ Bp,
                  const T* __restrict__ Wp, T* __restrict__ out, int64_t s, int64_t e, int64_t C, int m1_rt, int n_rt) {
  const int m1 = M1 > 0 ? M1 : m1_rt;
  const int n = N > 0 ? N : n_rt;
  for (int64_t r = s; r < e; ++r) {
    const T* __restrict__ xr = x + r * C;
    T* __restrict__ orow = out + r * C;
#pragma GCC ivdep
    for (int64_t c = 0; c < C; ++c) {
      const T xv = xr[c];
      T P = Ap[(m1 - 1) * C + c];
      for (int k = m1 - 2; k >= 0; --k) P = P * xv + Ap[k * C + c];
      T q = Bp[(n - 1) * C + c];
      for (int k = n - 2; k >= 0; --k) q = q * xv + Bp[k * C + c];
      q *= xv;
      const T sig = T(1) / (T(1) + exp_poly(-xv));
      orow[c] = xv * sig + Wp[c] * P / std::sqrt(T(1) + q * q);
    }
  }
}

template <typename T, int M1, int N>
void forward_impl(const T* x, const T* a, const T* b, const T* w, T* out, int64_t rows, int64_t C, int64_t G,
                  int m1, int n) {
  const auto A = expand(a, G, m1, C), B = expand(b, G, n, C), W = expand(w, G, 1, C);
  at::parallel_for(0, rows, 256, [&](int64_t s, int64_t e) {
    forward_rows<T, M1, N>(x, A.data(), B.data(), W.data(), out, s, e, C, m1, n);
  });
}

template <typename T, int M1, int N>
void backward_rows(const T* __restrict__ x, const T* __restrict__ grad, const T* __restrict__ Ap,
                   const T* __restrict__ Bp, const T* __restrict__ Wp, T* __restrict__ gx, T* __restrict__ acc,
                   int64_t s, int64_t e, int64_t C, int m1_rt, int n_rt) {
  const int m1 = M1 > 0 ? M1 : m1_rt;
  const int n = N > 0 ? N : n_rt;
  for (int64_t r = s; r < e; ++r) {
    const T* __restrict__ xr = x + r * C;
    const T* __restrict__ gr = grad + r * C;
    T* __restrict__ gxr = gx + r * C;
#pragma GCC ivdep
    for (int64_t c = 0; c < C; ++c) {
      const T xv = xr[c], g = gr[c], wg = Wp[c];
      T P = Ap[(m1 - 1) * C + c], dP = 0;
      for (int k = m1 - 2; k >= 0; --k) {
        dP = dP * xv + P;
        P = P * xv + Ap[k * C + c];
      }
      T qin = Bp[(n - 1) * C + c], dqin = 0;
      for (int k = n - 2; k >= 0; --k) {
        dqin = dqin * xv + qin;
        qin = qin * xv + Bp[k * C + c];
      }
      const T Q = xv * qin;
      const T dQ = qin + xv * dqin;
      const T sq = T(1) / std::sqrt(T(1) + Q * Q);
      const T s3 = sq * sq * sq;
      const T sig = T(1) / (T(1) + exp_poly(-xv));
      gxr[c] = g * (sig * (T(1) + xv * (T(1) - sig)) + wg * (dP * sq - P * Q * dQ * s3));
      const T gP = g * wg * sq;
      const T gQ = -g * wg * P * Q * s3;
      T xp = T(1);
      for (int k = 0; k < m1; ++k) {
        acc[k * C + c] += gP * xp;
        xp *= xv;
      }
      xp = xv;
      for (int k = 0; k < n; ++k) {
        acc[(m1 + k) * C + c] += gQ * xp;
        xp *= xv;
      }
      acc[(m1 + n) * C + c] += g * P * sq;
    }
  }
}

template <typename T, int M1, int N>
void backward_impl(const T* x, const T* a, const T* b, const T* w, const T* grad, T* gx, double* ga, double* gb,
                   double* gw, int64_t rows, int64_t C, int64_t G, int m1, int n) {
  const auto A = expand(a, G, m1, C), B = expand(b, G, n, C), W = expand(w, G, 1, C);
  const int K = m1 + n + 1;  // per channel: m1 a-grads, n b-grads, 1 w-grad
  const int64_t chunks = std::max<int64_t>(1, std::min<int64_t>(rows / 256 + 1, 4 * at::get_num_threads()));
  const int64_t per = (rows + chunks - 1) / chunks;
  std::vector<double> partial(chunks * K * C, 0.0);
  at::parallel_for(0, chunks, 1, [&](int64_t cs, int64_t ce) {
    std::vector<T> block(K * C);
    for (int64_t ch = cs; ch < ce; ++ch) {
      double* total = partial.data() + ch * K * C;
      const int64_t s = ch * per, e = std::min(rows, s + per);
      for (int64_t r0 = s; r0 < e; r0 += 128) {  // short float sums, flushed into double
        std::fill(block.begin(), block.end(), T(0));
        backward_rows<T, M1, N>(x, grad, A.data(), B.data(), W.data(), gx, block.data(), r0,
                                std::min(e, r0 + 128), C, m1, n);
        for (int64_t i = 0; i < K * C; ++i) total[i] += double(block[i]);
      }
    }
  });
  const int64_t cpg = C / G;
  for (int64_t ch = 0; ch < chunks; ++ch) {
    const double* acc = partial.data() + ch * K * C;
    for (int64_t c = 0; c < C; ++c) {
      const int64_t g = c / cpg;
      for (int k = 0; k < m1; ++k) ga[g * m1 + k] += acc[k * C + c];
      for (int k = 0; k < n; ++k) gb[g * n + k] += acc[(m1 + k) * C + c];
      gw[g] += acc[(m1 + n) * C + c];
    }
  }
}

}  // namespace

torch::Tensor rational_forward(torch::Tensor x, torch::Tensor a, torch::Tensor b, torch::Tensor w) {
  TORCH_CHECK(x.device().is_cpu(), "rational_forward: CPU tensors only");
  x = x.contiguous();
  a = a.contiguous().to(x.dtype());
  b = b.contiguous().to(x.dtype());
  w = w.contiguous().to(x.dtype());
  auto out = torch::empty_like(x);
  const int64_t C = x.size(-1), G = a.size(0);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "rational_forward", [&] {
    auto fn = (a.size(1) == 6 && b.size(1) == 4) ? forward_impl<scalar_t, 6, 4> : forward_impl<scalar_t, 0, 0>;
    fn(x.data_ptr<scalar_t>(), a.data_ptr<scalar_t>(), b.data_ptr<scalar_t>(), w.data_ptr<scalar_t>(),
       out.data_ptr<scalar_t>(), x.numel() / C, C, G, a.size(1), b.size(1));
  });
  return out;
}

std::vector<torch::Tensor> rational_backward(torch::Tensor x, torch::Tensor a, torch::Tensor b, torch::Tensor w,
                                             torch::Tensor grad) {
  TORCH_CHECK(x.device().is_cpu(), "rational_backward: CPU tensors only");
  x = x.contiguous();
  grad = grad.contiguous().to(x.dtype());
  auto ac = a.contiguous().to(x.dtype());
  auto bc = b.contiguous().to(x.dtype());
  auto wc = w.contiguous().to(x.dtype());
  auto gx = torch::empty_like(x);
  auto opts = torch::TensorOptions().dtype(torch::kFloat64);
  auto ga = torch::zeros({a.size(0), a.size(1)}, opts);
  auto gb = torch::zeros({b.size(0), b.size(1)}, opts);
  auto gw = torch::zeros({w.size(0)}, opts);
  const int64_t C = x.size(-1), G = a.size(0);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "rational_backward", [&] {
    auto fn = (a.size(1) == 6 && b.size(1) == 4) ? backward_impl<scalar_t, 6, 4> : backward_impl<scalar_t, 0, 0>;
    fn(x.data_ptr<scalar_t>(), ac.data_ptr<scalar_t>(), bc.data_ptr<scalar_t>(), wc.data_ptr<scalar_t>(),
       grad.data_ptr<scalar_t>(), gx.data_ptr<scalar_t>(), ga.data_ptr<double>(), gb.data_ptr<double>(),
       gw.data_ptr<double>(), x.numel() / C, C, G, a.size(1), b.size(1));
  });
  return {gx, ga.to(a.dtype()), gb.to(b.dtype()), gw.to(w.dtype())};
}
