// Fused CPU kernels of the rational KAN activation
//   phi(x) = SiLU(x) + w_g * P(x) / sqrt(1 + Q(x)^2),  P = sum_i a_gi x^i,  Q = sum_j b_gj x^j (j >= 1)
// x is (rows, C) contiguous; channel c belongs to group g = c / (C / G).
// forward: one pass. backward: one pass that writes grad_x and accumulates the
// coefficient gradients in per-chunk partial sums (double), reduced at the end.
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <cmath>
#include <vector>

namespace {

template <typename T>
inline void eval_point(T x, const T* a, int m1, const T* b, int n, T& P, T& dP, T& qin, T& dqin) {
  P = a[m1 - 1];
  dP = 0;
  for (int k = m1 - 2; k >= 0; --k) {
    dP = dP * x + P;
    P = P * x + a[k];
  }
  qin = b[n - 1];
  dqin = 0;
  for (int k = n - 2; k >= 0; --k) {
    dqin = dqin * x + qin;
    qin = qin * x + b[k];
  }
}

template <typename T>
void forward_impl(const T* x, const T* a, const T* b, const T* w, T* out, int64_t N, int64_t C, int64_t G,
                  int m1, int n) {
  const int64_t cpg = C / G;
  at::parallel_for(0, N, 4096, [&](int64_t s, int64_t e) {
    for (int64_t i = s; i < e; ++i) {
      const int64_t g = (i % C) / cpg;
      const T xv = x[i];
      const T* ag = a + g * m1;
      const T* bg = b + g * n;
      T P = ag[m1 - 1];
      for (int k = m1 - 2; k >= 0; --k) P = P * xv + ag[k];
      T q = bg[n - 1];
      for (int k = n - 2; k >= 0; --k) q = q * xv + bg[k];
      q *= xv;
      const T sig = T(1) / (T(1) + std::exp(-xv));
      out[i] = xv * sig + w[g] * P / std::sqrt(T(1) + q * q);
    }
  });
}

template <typename T>
void backward_impl(const T* x, const T* a, const T* b, const T* w, const T* grad, T* gx, double* ga, double* gb,
                   double* gw, int64_t N, int64_t C, int64_t G, int m1, int n) {
  const int64_t cpg = C / G;
  const int stride = m1 + n + 1;  // per group: m1 a-grads, n b-grads, 1 w-grad
  const int64_t chunks = std::max<int64_t>(1, std::min<int64_t>(N / 4096 + 1, 4 * at::get_num_threads()));
  const int64_t per = (N + chunks - 1) / chunks;
  std::vector<double> partial(chunks * G * stride, 0.0);
  at::parallel_for(0, chunks, 1, [&](int64_t cs, int64_t ce) {
    for (int64_t ch = cs; ch < ce; ++ch) {
      double* acc = partial.data() + ch * G * stride;
      const int64_t s = ch * per, e = std::min(N, s + per);
      for (int64_t i = s; i < e; ++i) {
        const int64_t g = (i % C) / cpg;
        const T xv = x[i], gr = grad[i], wg = w[g];
        T P, dP, qin, dqin;
        eval_point(xv, a + g * m1, m1, b + g * n, n, P, dP, qin, dqin);
        const T Q = xv * qin;
        const T dQ = qin + xv * dqin;
        const T sq = T(1) / std::sqrt(T(1) + Q * Q);
        const T s3 = sq * sq * sq;
        const T sig = T(1) / (T(1) + std::exp(-xv));
        gx[i] = gr * (sig * (T(1) + xv * (T(1) - sig)) + wg * (dP * sq - P * Q * dQ * s3));
        const double gP = double(gr * wg * sq);
        const double gQ = double(-gr * wg * P * Q * s3);
        double* ag = acc + g * stride;
        double xp = 1.0;
        const double xd = double(xv);
        const int top = std::max(m1, n + 1);
        for (int k = 0; k < top; ++k) {
          if (k < m1) ag[k] += gP * xp;
          if (k >= 1 && k <= n) ag[m1 + k - 1] += gQ * xp;
          xp *= xd;
        }
        ag[m1 + n] += double(gr * P * sq);
      }
    }
  });
  for (int64_t ch = 0; ch < chunks; ++ch) {
    const double* acc = partial.data() + ch * G * stride;
    for (int64_t g = 0; g < G; ++g) {
      for (int k = 0; k < m1; ++k) ga[g * m1 + k] += acc[g * stride + k];
      for (int k = 0; k < n; ++k) gb[g * n + k] += acc[g * stride + m1 + k];
      gw[g] += acc[g * stride + m1 + n];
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
    forward_impl<scalar_t>(x.data_ptr<scalar_t>(), a.data_ptr<scalar_t>(), b.data_ptr<scalar_t>(),
                           w.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), x.numel(), C, G, a.size(1), b.size(1));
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
    backward_impl<scalar_t>(x.data_ptr<scalar_t>(), ac.data_ptr<scalar_t>(), bc.data_ptr<scalar_t>(),
                            wc.data_ptr<scalar_t>(), grad.data_ptr<scalar_t>(), gx.data_ptr<scalar_t>(),
                            ga.data_ptr<double>(), gb.data_ptr<double>(), gw.data_ptr<double>(), x.numel(), C, G,
                            a.size(1), b.size(1));
  });
  return {gx, ga.to(a.dtype()), gb.to(b.dtype()), gw.to(w.dtype())};
}
