// CUDA backend of feature_moments (moments_cpu.cpp says what it computes). One warp per pixel:
// lane s holds slot s (K <= 32), the D channels of a block lie across the lanes, and Φ_o is
// summed in registers, 64 channels at a time, so a pixel reads its slots' bank rows (coalesced,
// from L2: the bank is small) and writes O values, where the rendered image would be O·D
// written and read twice. A pixel no kernel reaches costs one ballot.
#include <torch/library.h>

#include "cuda_common.cuh"

namespace nbf {
namespace cuda_detail {
namespace {

constexpr unsigned kFull = 0xffffffffu;
constexpr int kMomentThreads = 256;

__device__ __forceinline__ float warp_sum(float v) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(kFull, v, o);
  return v;
}

// This lane's slot (kernel index, -1 when empty or out of range, and weight) and the warp's mask
// of occupied slots.
__device__ __forceinline__ unsigned lane_slot(const int* __restrict__ idx, const float* __restrict__ w, long long p,
                                              int K, int N, int lane, int& k, float& wt) {
  k = -1;
  wt = 0.f;
  if (lane < K) {
    k = idx[p * K + lane];
    wt = w[p * K + lane];
    if (k >= N) k = -1;
  }
  return __ballot_sync(kFull, k >= 0);
}

// Channels c0 + lane and c0 + 32 + lane of Φ_o (zero past D).
__device__ __forceinline__ void block_chunk(const float* __restrict__ bank, unsigned occupied, int my_k, float my_w,
                                            int O, int D, int o, int c0, int lane, float& a, float& b) {
  a = 0.f;
  b = 0.f;
  const int ca = c0 + lane, cb = c0 + 32 + lane;
  for (unsigned m = occupied; m; m &= m - 1) {
    const int s = __ffs(m) - 1;
    const int k = __shfl_sync(kFull, my_k, s);
    const float ws = __shfl_sync(kFull, my_w, s);
    const float* row = bank + ((long long)k * O + o) * D;
    if (ca < D) a += ws * __ldg(row + ca);
    if (cb < D) b += ws * __ldg(row + cb);
  }
}

__global__ void moments_forward(const int* __restrict__ idx, const float* __restrict__ w,
                                const float* __restrict__ bank, const float* __restrict__ target, long long P,
                                int K, int N, int O, int D, float* __restrict__ dot, float* __restrict__ sq) {
  const long long p = (blockIdx.x * (long long)blockDim.x + threadIdx.x) / 32;
  const int lane = threadIdx.x % 32;
  if (p >= P) return;  // warp-uniform
  int my_k;
  float my_w;
  const unsigned occupied = lane_slot(idx, w, p, K, N, lane, my_k, my_w);
  const float* f = target + p * D;
  for (int o = 0; o < O; ++o) {
    float d = 0.f, q = 0.f;
    if (occupied) {
      for (int c0 = 0; c0 < D; c0 += 64) {
        float a, b;
        block_chunk(bank, occupied, my_k, my_w, O, D, o, c0, lane, a, b);
        const int ca = c0 + lane, cb = c0 + 32 + lane;
        if (ca < D) d += a * __ldg(f + ca);
        if (cb < D) d += b * __ldg(f + cb);
        q += a * a + b * b;
      }
      d = warp_sum(d);
      q = warp_sum(q);
    }
    if (lane == 0) {
      dot[p * O + o] = d;
      sq[p * O + o] = q;
    }
  }
}

__global__ void moments_backward(const int* __restrict__ idx, const float* __restrict__ w,
                                 const float* __restrict__ bank, const float* __restrict__ target,
                                 const float* __restrict__ g_dot, const float* __restrict__ g_sq, long long P, int K,
                                 int N, int O, int D, float* __restrict__ g_w) {
  const long long p = (blockIdx.x * (long long)blockDim.x + threadIdx.x) / 32;
  const int lane = threadIdx.x % 32;
  if (p >= P) return;
  int my_k;
  float my_w;
  const unsigned occupied = lane_slot(idx, w, p, K, N, lane, my_k, my_w);
  float acc = 0.f;  // ∂/∂w of this lane's slot
  const float* f = target + p * D;
  for (int o = 0; occupied && o < O; ++o) {
    const float gd = g_dot ? g_dot[p * O + o] : 0.f;
    const float gs2 = g_sq ? 2.f * g_sq[p * O + o] : 0.f;
    if (gd == 0.f && gs2 == 0.f) continue;  // warp-uniform
    for (int c0 = 0; c0 < D; c0 += 64) {
      float a = 0.f, b = 0.f;
      if (gs2 != 0.f) block_chunk(bank, occupied, my_k, my_w, O, D, o, c0, lane, a, b);
      const int ca = c0 + lane, cb = c0 + 32 + lane;
      // v = g_dot f + 2 g_sq Φ_o, this lane's two channels
      const float va = ca < D ? gd * __ldg(f + ca) + gs2 * a : 0.f;
      const float vb = cb < D ? gd * __ldg(f + cb) + gs2 * b : 0.f;
      for (unsigned m = occupied; m; m &= m - 1) {
        const int s = __ffs(m) - 1;
        const int k = __shfl_sync(kFull, my_k, s);
        const float* row = bank + ((long long)k * O + o) * D;
        float part = 0.f;
        if (ca < D) part += __ldg(row + ca) * va;
        if (cb < D) part += __ldg(row + cb) * vb;
        part = warp_sum(part);
        if (lane == s) acc += part;
      }
    }
  }
  if (lane < K) g_w[p * K + lane] = acc;  // 0 for an empty slot
}

int moment_blocks(long long pixels) { return int((pixels * 32 + kMomentThreads - 1) / kMomentThreads); }

}  // namespace
}  // namespace cuda_detail

using namespace cuda_detail;

std::tuple<at::Tensor, at::Tensor> feature_moments_forward_cuda(const at::Tensor& indices, const at::Tensor& weights,
                                                                const at::Tensor& features, const at::Tensor& target) {
  check_moments_inputs(indices, weights, features, target);
  check_cuda_inputs(weights);
  const c10::cuda::CUDAGuard guard(weights.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const int64_t K = indices.size(3), N = features.size(0), O = features.size(1), D = features.size(2);
  auto shape = indices.sizes().vec();
  shape.back() = O;
  // every (pixel, block) is written by the kernel
  at::Tensor dot = at::empty(shape, weights.options()), sq = at::empty(shape, weights.options());
  const long long pixels = indices.numel() / K;
  TORCH_CHECK_VALUE(N < INT_MAX && D < INT_MAX && O < INT_MAX, "features too large for int32 sizes");
  if (pixels == 0 || O == 0) return {dot, sq};
  moments_forward<<<moment_blocks(pixels), kMomentThreads, 0, stream>>>(
      indices.data_ptr<int>(), weights.data_ptr<float>(), features.data_ptr<float>(), target.data_ptr<float>(), pixels,
      int(K), int(N), int(O), int(D), dot.data_ptr<float>(), sq.data_ptr<float>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {dot, sq};
}

at::Tensor feature_moments_backward_cuda(const at::Tensor& indices, const at::Tensor& weights,
                                         const at::Tensor& features, const at::Tensor& target,
                                         const std::optional<at::Tensor>& grad_dot,
                                         const std::optional<at::Tensor>& grad_sq) {
  check_moments_inputs(indices, weights, features, target);
  check_cuda_inputs(weights);
  const std::pair<bool, bool> given = check_moments_cotangents(grad_dot, grad_sq, indices, features.size(1), weights);
  const c10::cuda::CUDAGuard guard(weights.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const int64_t K = indices.size(3), N = features.size(0), O = features.size(1), D = features.size(2);
  const long long pixels = indices.numel() / K;
  if (pixels == 0 || O == 0 || !(given.first || given.second)) return at::zeros_like(weights);
  at::Tensor g_w = at::empty_like(weights);  // every slot is written by the kernel
  moments_backward<<<moment_blocks(pixels), kMomentThreads, 0, stream>>>(
      indices.data_ptr<int>(), weights.data_ptr<float>(), features.data_ptr<float>(), target.data_ptr<float>(),
      given.first ? grad_dot->data_ptr<float>() : nullptr, given.second ? grad_sq->data_ptr<float>() : nullptr, pixels,
      int(K), int(N), int(O), int(D), g_w.data_ptr<float>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return g_w;
}

TORCH_LIBRARY_IMPL(nbf, CUDA, m) {
  m.impl("feature_moments_forward", &feature_moments_forward_cuda);
  m.impl("feature_moments_backward", &feature_moments_backward_cuda);
}

}  // namespace nbf
