// CPU backend of feature_moments (docs/renderer.md "Moments of the rendered features"): per
// pixel and feature block o, the rendered block Φ_o = Σ_s w_s φ[k_s, o] (the render's slots and
// a per-kernel bank of O blocks) enters only through ⟨Φ_o, f⟩ and |Φ_o|², so both are formed
// here from the slots, one pixel at a time, and the [B, H, W, O·D] image never exists.
// Backward (weights only): ∂/∂w_s = Σ_o ⟨φ[k_s, o], g_dot_o f + 2 g_sq_o Φ_o⟩.
// Every pixel is one task with a fixed summation order, so results do not depend on threads.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <Eigen/Core>

#include "../common/checks.h"
#include "render.h"

namespace nbf {
namespace {

template <typename T>
using Row = Eigen::Map<const Eigen::Matrix<T, 1, Eigen::Dynamic>>;

// Φ_o of one pixel into phi (D wide); slots whose index is outside 0..N-1 take no part.
template <typename T>
void block_of_pixel(const int32_t* idx, const T* w, int64_t K, const T* bank, int64_t N, int64_t O, int64_t D,
                    int64_t o, Eigen::Matrix<T, 1, Eigen::Dynamic>& phi) {
  phi.setZero();
  for (int64_t s = 0; s < K; ++s) {
    const int64_t k = idx[s];
    if (k < 0 || k >= N) continue;
    phi.noalias() += w[s] * Row<T>(bank + (k * O + o) * D, D);
  }
}

template <typename T>
void forward_impl(const at::Tensor& indices, const at::Tensor& weights, const at::Tensor& features,
                  const at::Tensor& target, at::Tensor& dot, at::Tensor& sq) {
  const int64_t K = indices.size(3), N = features.size(0), O = features.size(1), D = features.size(2);
  const int64_t pixels = indices.numel() / K;
  const int32_t* idx = indices.data_ptr<int32_t>();
  const T* w = weights.data_ptr<T>();
  const T* bank = features.data_ptr<T>();
  const T* f = target.data_ptr<T>();
  T* out_dot = dot.data_ptr<T>();
  T* out_sq = sq.data_ptr<T>();
  at::parallel_for(0, pixels, 256, [&](int64_t lo, int64_t hi) {
    Eigen::Matrix<T, 1, Eigen::Dynamic> phi(D);
    for (int64_t p = lo; p < hi; ++p) {
      const Row<T> fp(f + p * D, D);
      for (int64_t o = 0; o < O; ++o) {
        block_of_pixel(idx + p * K, w + p * K, K, bank, N, O, D, o, phi);
        out_dot[p * O + o] = phi.dot(fp);
        out_sq[p * O + o] = phi.squaredNorm();
      }
    }
  });
}

template <typename T>
void backward_impl(const at::Tensor& indices, const at::Tensor& weights, const at::Tensor& features,
                   const at::Tensor& target, const T* g_dot, const T* g_sq, at::Tensor& g_w) {
  const int64_t K = indices.size(3), N = features.size(0), O = features.size(1), D = features.size(2);
  const int64_t pixels = indices.numel() / K;
  const int32_t* idx = indices.data_ptr<int32_t>();
  const T* w = weights.data_ptr<T>();
  const T* bank = features.data_ptr<T>();
  const T* f = target.data_ptr<T>();
  T* out = g_w.data_ptr<T>();
  at::parallel_for(0, pixels, 256, [&](int64_t lo, int64_t hi) {
    Eigen::Matrix<T, 1, Eigen::Dynamic> phi(D), v(D);
    for (int64_t p = lo; p < hi; ++p) {
      const Row<T> fp(f + p * D, D);
      const int32_t* ip = idx + p * K;
      for (int64_t o = 0; o < O; ++o) {
        const T gd = g_dot ? g_dot[p * O + o] : T(0), gs = g_sq ? g_sq[p * O + o] : T(0);
        if (gd == T(0) && gs == T(0)) continue;
        v = gd * fp;
        if (gs != T(0)) {
          block_of_pixel(ip, w + p * K, K, bank, N, O, D, o, phi);
          v.noalias() += (T(2) * gs) * phi;
        }
        for (int64_t s = 0; s < K; ++s) {
          const int64_t k = ip[s];
          if (k < 0 || k >= N) continue;
          out[p * K + s] += Row<T>(bank + (k * O + o) * D, D).dot(v);
        }
      }
    }
  });
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> feature_moments_forward_cpu(const at::Tensor& indices, const at::Tensor& weights,
                                                               const at::Tensor& features, const at::Tensor& target) {
  check_moments_inputs(indices, weights, features, target);
  // callers of the op itself may pass any indices: never read past the bank
  TORCH_CHECK_VALUE(indices.numel() == 0 || indices.max().item<int32_t>() < features.size(0),
                    "indices hold a kernel index >= N = ", features.size(0));
  const int64_t O = features.size(1);
  auto shape = indices.sizes().vec();
  shape.back() = O;
  at::Tensor dot = at::zeros(shape, weights.options()), sq = at::zeros(shape, weights.options());
  if (indices.numel() == 0 || O == 0) return {dot, sq};
  AT_DISPATCH_FLOATING_TYPES(weights.scalar_type(), "feature_moments_forward_cpu",
                             [&] { forward_impl<scalar_t>(indices, weights, features, target, dot, sq); });
  return {dot, sq};
}

at::Tensor feature_moments_backward_cpu(const at::Tensor& indices, const at::Tensor& weights,
                                        const at::Tensor& features, const at::Tensor& target,
                                        const std::optional<at::Tensor>& grad_dot,
                                        const std::optional<at::Tensor>& grad_sq) {
  check_moments_inputs(indices, weights, features, target);
  const std::pair<bool, bool> given = check_moments_cotangents(grad_dot, grad_sq, indices, features.size(1), weights);
  TORCH_CHECK_VALUE(indices.numel() == 0 || indices.max().item<int32_t>() < features.size(0),
                    "indices hold a kernel index >= N = ", features.size(0));
  at::Tensor g_w = at::zeros_like(weights);
  if (indices.numel() == 0 || features.size(1) == 0 || !(given.first || given.second)) return g_w;
  AT_DISPATCH_FLOATING_TYPES(weights.scalar_type(), "feature_moments_backward_cpu", [&] {
    backward_impl<scalar_t>(indices, weights, features, target,
                            given.first ? grad_dot->data_ptr<scalar_t>() : nullptr,
                            given.second ? grad_sq->data_ptr<scalar_t>() : nullptr, g_w);
  });
  return g_w;
}

TORCH_LIBRARY_IMPL(nbf, CPU, m) {
  m.impl("feature_moments_forward", &feature_moments_forward_cpu);
  m.impl("feature_moments_backward", &feature_moments_backward_cpu);
}

}  // namespace nbf
