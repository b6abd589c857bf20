// Fused CPU kernels of the KAN layer.
// 1. The rational activation
//   phi(x) = SiLU(x) + w_g * P(x) / sqrt(1 + Q(x)^2),  P = sum_i a_gi x^i,  Q = sum_j b_gj x^j (j >= 1)
// x is (rows, C) contiguous; channel c belongs to group g = c / (C / G).
// The coefficients are expanded to per-channel tables so that the inner loop runs over
// the C contiguous channels of a row with no branches: the compiler vectorises it.
// backward: one pass writing grad_x and accumulating the coefficient gradients per
// channel and per thread (no cross-iteration reduction), reduced to groups at the end.
// 2. The neighbour block of the encoder and the cost volume,
//   out[r, c] = max_j phi(LayerNorm(centre[r] + ref[b, idx[r, j]]))[c]
// computed row by row so that the (rows, k, C) neighbour tensor is never written; its
// backward recomputes from the inputs and the saved argmax (see neighbour_backward).
// 3. k-nearest-neighbour search in 3-D: per query, squared distances to all M reference
//   points in one vectorised pass, then a sorted insertion buffer of size k; no (N, M)
//   matrix, only M floats per thread.
// 4, 5. Inference-only row kernels of the decoder (LayerNorm + rational, linear + SiLU):
//   see the end of the file.
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <atomic>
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

// phi(x) for channel c from the per-channel coefficient tables (Horner).
template <typename T>
inline __attribute__((always_inline)) T rational_value(T xv, const T* __restrict__ Ap, const T* __restrict__ Bp,
                                                        T wv, int64_t c, int64_t C, int m1, int n) {
  T P = Ap[(m1 - 1) * C + c];
#pragma GCC unroll 16
  for (int q = m1 - 2; q >= 0; --q) P = P * xv + Ap[q * C + c];
  T qv = Bp[(n - 1) * C + c];
#pragma GCC unroll 16
  for (int q = n - 2; q >= 0; --q) qv = qv * xv + Bp[q * C + c];
  qv *= xv;
  const T sig = T(1) / (T(1) + exp_poly(-xv));
  return xv * sig + wv * P / std::sqrt(T(1) + qv * qv);
}

// Per-channel coefficient gradients acc (K, C), rows a (m1), b (n), w (1), summed into
// their groups: ga (G, m1), gb (G, n), gw (G,).
inline void add_to_groups(const double* acc, int64_t C, int64_t G, int m1, int n, double* ga, double* gb,
                          double* gw) {
  const int64_t cpg = C / G;
  for (int64_t c = 0; c < C; ++c) {
    const int64_t g = c / cpg;
    for (int q = 0; q < m1; ++q) ga[g * m1 + q] += acc[q * C + c];
    for (int q = 0; q < n; ++q) gb[g * n + q] += acc[(m1 + q) * C + c];
    gw[g] += acc[(m1 + n) * C + c];
  }
}

// Gradient terms of g * phi(x) for channel c: d/dx, d/dP (times x^i gives the a_i
// gradient), d/dQ (times x^j gives b_j's) and d/dw.
template <typename T>
struct RationalGrad {
  T x, P, Q, w;
};

template <typename T>
inline __attribute__((always_inline)) RationalGrad<T> rational_grad(T xv, T g, const T* __restrict__ Ap,
                                                                     const T* __restrict__ Bp, T wg, int64_t c,
                                                                     int64_t C, int m1, int n) {
  T P = Ap[(m1 - 1) * C + c], dP = 0;
#pragma GCC unroll 16
  for (int q = m1 - 2; q >= 0; --q) {
    dP = dP * xv + P;
    P = P * xv + Ap[q * C + c];
  }
  T qin = Bp[(n - 1) * C + c], dqin = 0;
#pragma GCC unroll 16
  for (int q = n - 2; q >= 0; --q) {
    dqin = dqin * xv + qin;
    qin = qin * xv + Bp[q * C + c];
  }
  const T Q = xv * qin;
  const T dQ = qin + xv * dqin;
  const T sq = T(1) / std::sqrt(T(1) + Q * Q);
  const T s3 = sq * sq * sq;
  const T sig = T(1) / (T(1) + exp_poly(-xv));
  return {g * (sig * (T(1) + xv * (T(1) - sig)) + wg * (dP * sq - P * Q * dQ * s3)), g * wg * sq,
          -g * wg * P * Q * s3, g * P * sq};
}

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
      orow[c] = rational_value(xr[c], Ap, Bp, Wp[c], c, C, m1, n);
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
      const T xv = xr[c];
      const RationalGrad<T> rg = rational_grad(xv, gr[c], Ap, Bp, Wp[c], c, C, m1, n);
      gxr[c] = rg.x;
      const T gP = rg.P, gQ = rg.Q;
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
      acc[(m1 + n) * C + c] += rg.w;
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
  for (int64_t ch = 0; ch < chunks; ++ch) add_to_groups(partial.data() + ch * K * C, C, G, m1, n, ga, gb, gw);
}

// ---------------------------------------------------------------------------------------
// The neighbour block: LayerNorm -> rational -> max over the k neighbours of each row.

// LayerNorm statistics of h (C values): the mean and 1 / sqrt(biased variance + eps), in
// two passes.
template <typename T>
inline void layer_norm_stats(const T* __restrict__ h, int64_t C, T eps, T& mean, T& rstd) {
  T sum = 0;
#pragma omp simd reduction(+ : sum)
  for (int64_t c = 0; c < C; ++c) sum += h[c];
  mean = sum / T(C);
  T var = 0;
#pragma omp simd reduction(+ : var)
  for (int64_t c = 0; c < C; ++c) {
    const T d = h[c] - mean;
    var += d * d;
  }
  rstd = T(1) / std::sqrt(var / T(C) + eps);
}

// h = cr + rr (C values) and its LayerNorm statistics.
template <typename T>
inline void row_stats(const T* __restrict__ cr, const T* __restrict__ rr, T* __restrict__ h, int64_t C, T eps,
                      T& mean, T& rstd) {
#pragma omp simd
  for (int64_t c = 0; c < C; ++c) h[c] = cr[c] + rr[c];
  layer_norm_stats(h, C, eps, mean, rstd);
}

// Workspace per thread: k * C neighbour rows, C activations, k means and k rstds.
// The statistics of all k rows are computed first (independent reductions the CPU
// overlaps), then the activation row by row into a buffer, then the running max: kept in
// separate loops, each vectorises cleanly (a fused max-and-argmax in the activation loop
// ran at half the speed).
template <typename T, int M1, int N>
void neighbour_forward_rows(const T* __restrict__ centre, const T* __restrict__ ref, const int64_t* __restrict__ idx,
                            const T* __restrict__ gamma, const T* __restrict__ beta, const T* __restrict__ Ap,
                            const T* __restrict__ Bp, const T* __restrict__ Wp, T* __restrict__ out,
                            int32_t* __restrict__ amax, T* __restrict__ work, int64_t s, int64_t e,
                            int64_t rows_per_batch, int64_t M, int64_t k, int64_t C, T eps, int m1_rt, int n_rt,
                            bool& bad_index) {
  const int m1 = M1 > 0 ? M1 : m1_rt;
  const int n = N > 0 ? N : n_rt;
  T* __restrict__ h = work;
  T* __restrict__ phi = work + k * C;
  T* __restrict__ means = phi + C;
  T* __restrict__ rstds = means + k;
  for (int64_t r = s; r < e; ++r) {
    const int64_t bM = (r / rows_per_batch) * M;
    const T* __restrict__ cr = centre + r * C;
    T* __restrict__ o = out + r * C;
    int32_t* __restrict__ am = amax + r * C;
    for (int64_t j = 0; j < k; ++j) {
      const int64_t m = idx[r * k + j];
      if (m < 0 || m >= M) {  // refused by the caller after the loop; never read out of range
        bad_index = true;
        return;
      }
      row_stats(cr, ref + (bM + m) * C, h + j * C, C, eps, means[j], rstds[j]);
    }
    for (int64_t j = 0; j < k; ++j) {
      const T* __restrict__ hj = h + j * C;
      const T mean = means[j], rstd = rstds[j];
#pragma omp simd
      for (int64_t c = 0; c < C; ++c) {
        phi[c] = rational_value((hj[c] - mean) * rstd * gamma[c] + beta[c], Ap, Bp, Wp[c], c, C, m1, n);
      }
      if (j == 0) {
        for (int64_t c = 0; c < C; ++c) {
          o[c] = phi[c];
          am[c] = 0;
        }
      } else {
        const int32_t jj = static_cast<int32_t>(j);
#pragma omp simd
        for (int64_t c = 0; c < C; ++c) {  // strictly greater: the first neighbour wins ties
          const bool better = phi[c] > o[c];
          o[c] = better ? phi[c] : o[c];
          am[c] = better ? jj : am[c];
        }
      }
    }
  }
}

template <typename T, int M1, int N>
void neighbour_forward_impl(const T* centre, const T* ref, const int64_t* idx, const T* gamma, const T* beta,
                            const T* a, const T* b, const T* w, T* out, int32_t* amax, int64_t rows,
                            int64_t rows_per_batch, int64_t M, int64_t k, int64_t C, int64_t G, T eps, int m1, int n) {
  const auto A = expand(a, G, m1, C), B = expand(b, G, n, C), W = expand(w, G, 1, C);
  std::atomic<bool> bad{false};
  at::parallel_for(0, rows, 8, [&](int64_t s, int64_t e) {
    std::vector<T> work((k + 1) * C + 2 * k);
    bool bad_here = false;
    neighbour_forward_rows<T, M1, N>(centre, ref, idx, gamma, beta, A.data(), B.data(), W.data(), out, amax,
                                     work.data(), s, e, rows_per_batch, M, k, C, eps, m1, n, bad_here);
    if (bad_here) bad = true;
  });
  TORCH_CHECK(!bad, "neighbour kernels: idx out of range [0, ", M, ")");
}

template <typename T, int M1, int N>
void neighbour_backward_item(const T* __restrict__ centre, const T* __restrict__ ref, const int64_t* __restrict__ idx,
                             const T* __restrict__ gamma, const T* __restrict__ beta, const T* __restrict__ Ap,
                             const T* __restrict__ Bp, const T* __restrict__ Wp, const int32_t* __restrict__ amax,
                             const T* __restrict__ grad, T* __restrict__ g_centre, T* __restrict__ g_ref,
                             double* __restrict__ acc, int64_t r0, int64_t r1, int64_t bM, int64_t k, int64_t C, T eps,
                             int m1_rt, int n_rt) {
  const int m1 = M1 > 0 ? M1 : m1_rt;
  const int n = N > 0 ? N : n_rt;
  std::vector<T> h(C), u(C), wxh(C), means(k), rstds(k), su(k), sux(k);
  for (int64_t r = r0; r < r1; ++r) {
    const T* __restrict__ cr = centre + r * C;
    const int32_t* __restrict__ am = amax + r * C;
    const T* __restrict__ g = grad + r * C;
    const int64_t* __restrict__ ir = idx + r * k;
    for (int64_t j = 0; j < k; ++j) {
      row_stats(cr, ref + (bM + ir[j]) * C, h.data(), C, eps, means[j], rstds[j]);
      su[j] = 0;
      sux[j] = 0;
    }
    // The winner of each channel in three loops, so that the middle one (the rational's
    // gradient, most of the work) vectorises: gather the winners' normalised inputs,
    // then the per-channel gradients, then the per-neighbour sums the LayerNorm needs.
    for (int64_t c = 0; c < C; ++c) {
      const int32_t j = am[c];
      wxh[c] = (cr[c] + ref[(bM + ir[j]) * C + c] - means[j]) * rstds[j];
    }
#pragma omp simd
    for (int64_t c = 0; c < C; ++c) {
      const T xh = wxh[c];
      const T xv = xh * gamma[c] + beta[c];
      const RationalGrad<T> rg = rational_grad(xv, g[c], Ap, Bp, Wp[c], c, C, m1, n);
      const T gy = rg.x;
      const double gP = double(rg.P), gQ = double(rg.Q), xd = double(xv);
      double xp = 1.0;
#pragma GCC unroll 16
      for (int q = 0; q < m1; ++q) {
        acc[q * C + c] += gP * xp;
        xp *= xd;
      }
      xp = xd;
#pragma GCC unroll 16
      for (int q = 0; q < n; ++q) {
        acc[(m1 + q) * C + c] += gQ * xp;
        xp *= xd;
      }
      acc[(m1 + n) * C + c] += double(rg.w);
      acc[(m1 + n + 1) * C + c] += double(gy * xh);
      acc[(m1 + n + 2) * C + c] += double(gy);
      u[c] = gy * gamma[c];
    }
    for (int64_t c = 0; c < C; ++c) {
      su[am[c]] += u[c];
      sux[am[c]] += u[c] * wxh[c];
    }
    T* __restrict__ gc = g_centre + r * C;
    for (int64_t j = 0; j < k; ++j) {
      const T* __restrict__ rr = ref + (bM + ir[j]) * C;
      T* __restrict__ gr = g_ref + (bM + ir[j]) * C;
      const T mean = means[j], rstd = rstds[j], mu = su[j] / T(C), mux = sux[j] / T(C);
      const int32_t jj = static_cast<int32_t>(j);
#pragma omp simd
      for (int64_t c = 0; c < C; ++c) {
        const T xh = (cr[c] + rr[c] - mean) * rstd;
        const T uc = am[c] == jj ? u[c] : T(0);
        const T gh = rstd * (uc - mu - xh * mux);
        gc[c] += gh;
        gr[c] += gh;
      }
    }
  }
}

template <typename T, int M1, int N>
void neighbour_backward_impl(const T* centre, const T* ref, const int64_t* idx, const T* gamma, const T* beta,
                             const T* a, const T* b, const T* w, const int32_t* amax, const T* grad, T* g_centre,
                             T* g_ref, double* ga, double* gb, double* gw, double* ggamma, double* gbeta, int64_t batch,
                             int64_t rows_per_batch, int64_t M, int64_t k, int64_t C, int64_t G, T eps, int m1, int n) {
  const auto A = expand(a, G, m1, C), B = expand(b, G, n, C), W = expand(w, G, 1, C);
  const int K = m1 + n + 3;
  std::vector<double> partial(batch * K * C, 0.0);
  at::parallel_for(0, batch, 1, [&](int64_t bs, int64_t be) {
    for (int64_t bi = bs; bi < be; ++bi)
      neighbour_backward_item<T, M1, N>(centre, ref, idx, gamma, beta, A.data(), B.data(), W.data(), amax, grad,
                                        g_centre, g_ref, partial.data() + bi * K * C, bi * rows_per_batch,
                                        (bi + 1) * rows_per_batch, bi * M, k, C, eps, m1, n);
  });
  for (int64_t bi = 0; bi < batch; ++bi) {
    const double* acc = partial.data() + bi * K * C;
    add_to_groups(acc, C, G, m1, n, ga, gb, gw);
    for (int64_t c = 0; c < C; ++c) {
      ggamma[c] += acc[(m1 + n + 1) * C + c];
      gbeta[c] += acc[(m1 + n + 2) * C + c];
    }
  }
}

// ---------------------------------------------------------------------------------------
// k nearest neighbours. ref is given as (B, 3, M) (coordinates in rows) so that the
// distance loop vectorises. Ties go to the lower reference index.
template <typename T>
void knn_rows(const T* __restrict__ query, const T* __restrict__ ref_t, int64_t* __restrict__ out,
              T* __restrict__ d, T* __restrict__ best_d, int64_t* __restrict__ best_i, int64_t s, int64_t e,
              int64_t rows_per_batch, int64_t M, int64_t k) {
  for (int64_t r = s; r < e; ++r) {
    const T* __restrict__ rx = ref_t + (r / rows_per_batch) * 3 * M;
    const T* __restrict__ ry = rx + M;
    const T* __restrict__ rz = ry + M;
    const T qx = query[3 * r], qy = query[3 * r + 1], qz = query[3 * r + 2];
#pragma omp simd
    for (int64_t m = 0; m < M; ++m) {
      const T dx = rx[m] - qx, dy = ry[m] - qy, dz = rz[m] - qz;
      d[m] = dx * dx + dy * dy + dz * dz;
    }
    int64_t filled = 0;
    for (int64_t m = 0; m < M; ++m) {
      const T dm = d[m];
      if (filled == k && !(dm < best_d[k - 1])) continue;
      int64_t pos = filled < k ? filled++ : k - 1;
      while (pos > 0 && best_d[pos - 1] > dm) {  // strictly greater: earlier indices stay first
        best_d[pos] = best_d[pos - 1];
        best_i[pos] = best_i[pos - 1];
        --pos;
      }
      best_d[pos] = dm;
      best_i[pos] = m;
    }
    std::memcpy(out + r * k, best_i, k * sizeof(int64_t));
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

namespace {
void check_neighbour_args(const torch::Tensor& centre, const torch::Tensor& ref, const torch::Tensor& idx) {
  TORCH_CHECK(centre.device().is_cpu() && ref.device().is_cpu(), "neighbour kernels: CPU tensors only");
  TORCH_CHECK(centre.dim() == 3 && ref.dim() == 3 && idx.dim() == 3, "neighbour kernels: centre (B, N, C), ref (B, M, C), idx (B, N, k)");
  TORCH_CHECK(centre.size(0) == ref.size(0) && centre.size(0) == idx.size(0) && centre.size(1) == idx.size(1) &&
                  centre.size(2) == ref.size(2), "neighbour kernels: mismatched shapes");
  TORCH_CHECK(idx.scalar_type() == torch::kInt64, "neighbour kernels: idx must be int64");
}
}  // namespace

// out (B, N, C) = max_j phi(LayerNorm(centre[b, i] + ref[b, idx[b, i, j]])), and the int32
// argmax j per (b, i, c) that the backward needs.
std::vector<torch::Tensor> neighbour_forward(torch::Tensor centre, torch::Tensor ref, torch::Tensor idx,
                                             torch::Tensor gamma, torch::Tensor beta, torch::Tensor a, torch::Tensor b,
                                             torch::Tensor w, double eps) {
  check_neighbour_args(centre, ref, idx);
  centre = centre.contiguous();
  ref = ref.contiguous().to(centre.dtype());
  idx = idx.contiguous();
  const auto dt = centre.dtype();
  gamma = gamma.contiguous().to(dt);
  beta = beta.contiguous().to(dt);
  a = a.contiguous().to(dt);
  b = b.contiguous().to(dt);
  w = w.contiguous().to(dt);
  auto out = torch::empty_like(centre);
  auto amax = torch::empty(centre.sizes(), centre.options().dtype(torch::kInt32));
  const int64_t B = centre.size(0), N = centre.size(1), C = centre.size(2), k = idx.size(2), G = a.size(0);
  if (k == 0 || N == 0) return {out.fill_(0), amax.fill_(0)};
  AT_DISPATCH_FLOATING_TYPES(centre.scalar_type(), "neighbour_forward", [&] {
    auto fn = (a.size(1) == 6 && b.size(1) == 4) ? neighbour_forward_impl<scalar_t, 6, 4>
                                                 : neighbour_forward_impl<scalar_t, 0, 0>;
    fn(centre.data_ptr<scalar_t>(), ref.data_ptr<scalar_t>(), idx.data_ptr<int64_t>(), gamma.data_ptr<scalar_t>(),
       beta.data_ptr<scalar_t>(), a.data_ptr<scalar_t>(), b.data_ptr<scalar_t>(), w.data_ptr<scalar_t>(),
       out.data_ptr<scalar_t>(), amax.data_ptr<int32_t>(), B * N, N, ref.size(1), k, C, G, scalar_t(eps), a.size(1),
       b.size(1));
  });
  return {out, amax};
}

// Gradients of sum(grad * out) w.r.t. centre, ref, gamma, beta, a, b, w. idx and amax are those of a
// neighbour_forward call on the same tensors (which refused any index out of range).
std::vector<torch::Tensor> neighbour_backward(torch::Tensor centre, torch::Tensor ref, torch::Tensor idx,
                                              torch::Tensor gamma, torch::Tensor beta, torch::Tensor a,
                                              torch::Tensor b, torch::Tensor w, double eps, torch::Tensor amax,
                                              torch::Tensor grad) {
  check_neighbour_args(centre, ref, idx);
  centre = centre.contiguous();
  const auto dt = centre.dtype();
  ref = ref.contiguous().to(dt);
  idx = idx.contiguous();
  amax = amax.contiguous();
  grad = grad.contiguous().to(dt);
  auto gc = gamma.contiguous().to(dt), bc = beta.contiguous().to(dt);
  auto ac = a.contiguous().to(dt), bq = b.contiguous().to(dt), wc = w.contiguous().to(dt);
  auto g_centre = torch::zeros_like(centre);
  auto g_ref = torch::zeros_like(ref);
  auto opts = torch::TensorOptions().dtype(torch::kFloat64);
  auto ga = torch::zeros({a.size(0), a.size(1)}, opts), gb = torch::zeros({b.size(0), b.size(1)}, opts);
  auto gw = torch::zeros({w.size(0)}, opts), ggamma = torch::zeros({gamma.size(0)}, opts),
       gbeta = torch::zeros({beta.size(0)}, opts);
  const int64_t B = centre.size(0), N = centre.size(1), C = centre.size(2), k = idx.size(2), G = a.size(0);
  if (k > 0 && N > 0) {
    AT_DISPATCH_FLOATING_TYPES(centre.scalar_type(), "neighbour_backward", [&] {
      auto fn = (a.size(1) == 6 && b.size(1) == 4) ? neighbour_backward_impl<scalar_t, 6, 4>
                                                   : neighbour_backward_impl<scalar_t, 0, 0>;
      fn(centre.data_ptr<scalar_t>(), ref.data_ptr<scalar_t>(), idx.data_ptr<int64_t>(), gc.data_ptr<scalar_t>(),
         bc.data_ptr<scalar_t>(), ac.data_ptr<scalar_t>(), bq.data_ptr<scalar_t>(), wc.data_ptr<scalar_t>(),
         amax.data_ptr<int32_t>(), grad.data_ptr<scalar_t>(), g_centre.data_ptr<scalar_t>(),
         g_ref.data_ptr<scalar_t>(), ga.data_ptr<double>(), gb.data_ptr<double>(), gw.data_ptr<double>(),
         ggamma.data_ptr<double>(), gbeta.data_ptr<double>(), B, N, ref.size(1), k, C, G, scalar_t(eps), a.size(1),
         b.size(1));
    });
  }
  return {g_centre, g_ref, ggamma.to(gamma.dtype()), gbeta.to(beta.dtype()), ga.to(a.dtype()), gb.to(b.dtype()),
          gw.to(w.dtype())};
}

// Indices (B, N, k) of the k nearest ref (B, M, 3) points of each query (B, N, 3) point,
// nearest first; k <= M.
torch::Tensor knn_forward(torch::Tensor query, torch::Tensor ref, int64_t k) {
  TORCH_CHECK(query.device().is_cpu() && ref.device().is_cpu(), "knn_forward: CPU tensors only");
  TORCH_CHECK(query.dim() == 3 && ref.dim() == 3 && query.size(2) == 3 && ref.size(2) == 3 &&
                  query.size(0) == ref.size(0), "knn_forward: query (B, N, 3) and ref (B, M, 3)");
  TORCH_CHECK(k >= 1 && k <= ref.size(1), "knn_forward: need 1 <= k <= M");
  query = query.contiguous();
  auto ref_t = ref.to(query.dtype()).transpose(1, 2).contiguous();
  const int64_t B = query.size(0), N = query.size(1), M = ref.size(1);
  auto out = torch::empty({B, N, k}, query.options().dtype(torch::kInt64));
  AT_DISPATCH_FLOATING_TYPES(query.scalar_type(), "knn_forward", [&] {
    const scalar_t* q = query.data_ptr<scalar_t>();
    const scalar_t* rt = ref_t.data_ptr<scalar_t>();
    int64_t* o = out.data_ptr<int64_t>();
    at::parallel_for(0, B * N, 16, [&](int64_t s, int64_t e) {
      std::vector<scalar_t> d(M), best_d(k);
      std::vector<int64_t> best_i(k);
      knn_rows<scalar_t>(q, rt, o, d.data(), best_d.data(), best_i.data(), s, e, N, M, k);
    });
  });
  return out;
}

// ---------------------------------------------------------------------------------------
// Inference only (no backward): the decoder's per-step layers fused row by row, so that
// each (rows, C) activation is read and written once instead of once per op.
// 4. LayerNorm then the rational: out[r] = phi(gamma * (x[r] - mean) * rstd + beta).
// 5. SiLU of a narrow linear map: out[r, o] = silu(bias[o] + sum_k x[r, k] W[o, k]) for
//    K input channels (the decoder's flow projection, K = 3).
namespace {

template <typename T, int M1, int N>
void norm_rational_rows(const T* __restrict__ x, const T* __restrict__ gamma, const T* __restrict__ beta,
                        const T* __restrict__ Ap, const T* __restrict__ Bp, const T* __restrict__ Wp,
                        T* __restrict__ out, int64_t s, int64_t e, int64_t C, T eps, int m1_rt, int n_rt) {
  const int m1 = M1 > 0 ? M1 : m1_rt;
  const int n = N > 0 ? N : n_rt;
  for (int64_t r = s; r < e; ++r) {
    const T* __restrict__ xr = x + r * C;
    T* __restrict__ o = out + r * C;
    T mean, rstd;
    layer_norm_stats(xr, C, eps, mean, rstd);
#pragma omp simd
    for (int64_t c = 0; c < C; ++c) {
      o[c] = rational_value((xr[c] - mean) * rstd * gamma[c] + beta[c], Ap, Bp, Wp[c], c, C, m1, n);
    }
  }
}

template <typename T>
void linear_silu_rows(const T* __restrict__ x, const T* __restrict__ wt, const T* __restrict__ bias,
                      T* __restrict__ out, int64_t s, int64_t e, int64_t K, int64_t O) {
  for (int64_t r = s; r < e; ++r) {
    const T* __restrict__ xr = x + r * K;
    T* __restrict__ o = out + r * O;
#pragma omp simd
    for (int64_t j = 0; j < O; ++j) o[j] = bias[j];
    for (int64_t k = 0; k < K; ++k) {
      const T xv = xr[k];
      const T* __restrict__ wk = wt + k * O;
#pragma omp simd
      for (int64_t j = 0; j < O; ++j) o[j] += xv * wk[j];
    }
#pragma omp simd
    for (int64_t j = 0; j < O; ++j) o[j] = o[j] / (T(1) + exp_poly(-o[j]));
  }
}

}  // namespace

// x (..., C) -> phi(LayerNorm(x)) (..., C): gamma, beta (C,), a (G, m+1), b (G, n), w (G,).
torch::Tensor norm_rational_forward(torch::Tensor x, torch::Tensor gamma, torch::Tensor beta, torch::Tensor a,
                                    torch::Tensor b, torch::Tensor w, double eps) {
  TORCH_CHECK(x.device().is_cpu(), "norm_rational_forward: CPU tensors only");
  x = x.contiguous();
  const int64_t C = x.size(-1), G = a.size(0);
  TORCH_CHECK(C > 0 && gamma.numel() == C && beta.numel() == C && G > 0 && C % G == 0,
              "norm_rational_forward: C >= 1 channels, gamma and beta need C values and C must split into G groups");
  auto out = torch::empty_like(x);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "norm_rational_forward", [&] {
    auto g = gamma.contiguous().to(x.dtype()), bt = beta.contiguous().to(x.dtype());
    auto ac = a.contiguous().to(x.dtype()), bc = b.contiguous().to(x.dtype()), wc = w.contiguous().to(x.dtype());
    const int m1 = ac.size(1), n = bc.size(1);
    const auto A = expand(ac.data_ptr<scalar_t>(), G, m1, C), B = expand(bc.data_ptr<scalar_t>(), G, n, C),
               W = expand(wc.data_ptr<scalar_t>(), G, 1, C);
    auto fn = (m1 == 6 && n == 4) ? norm_rational_rows<scalar_t, 6, 4> : norm_rational_rows<scalar_t, 0, 0>;
    const scalar_t* xp = x.data_ptr<scalar_t>();
    scalar_t* op = out.data_ptr<scalar_t>();
    at::parallel_for(0, x.numel() / C, 64, [&](int64_t s, int64_t e) {
      fn(xp, g.data_ptr<scalar_t>(), bt.data_ptr<scalar_t>(), A.data(), B.data(), W.data(), op, s, e, C,
         static_cast<scalar_t>(eps), m1, n);
    });
  });
  return out;
}

// x (..., K) -> silu(x W^T + bias) (..., O): weight (O, K), bias (O,).
torch::Tensor linear_silu_forward(torch::Tensor x, torch::Tensor weight, torch::Tensor bias) {
  TORCH_CHECK(x.device().is_cpu(), "linear_silu_forward: CPU tensors only");
  TORCH_CHECK(weight.dim() == 2 && weight.size(1) == x.size(-1) && bias.numel() == weight.size(0),
              "linear_silu_forward: x (..., K), weight (O, K), bias (O,)");
  TORCH_CHECK(weight.size(1) > 0, "linear_silu_forward: K must be at least 1");
  x = x.contiguous();
  const int64_t K = weight.size(1), O = weight.size(0);
  auto sizes = x.sizes().vec();
  sizes.back() = O;
  auto out = torch::empty(sizes, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "linear_silu_forward", [&] {
    auto wt = weight.to(x.dtype()).t().contiguous();  // (K, O): the output loop runs over contiguous columns
    auto bc = bias.contiguous().to(x.dtype());
    const scalar_t* xp = x.data_ptr<scalar_t>();
    scalar_t* op = out.data_ptr<scalar_t>();
    at::parallel_for(0, x.numel() / K, 64, [&](int64_t s, int64_t e) {
      linear_silu_rows<scalar_t>(xp, wt.data_ptr<scalar_t>(), bc.data_ptr<scalar_t>(), op, s, e, K, O);
    });
  });
  return out;
}
