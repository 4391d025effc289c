// CUDA kernel-major sort (slots grouped by kernel through a stable radix sort), the per-kernel
// feature reductions it feeds (splat, feature gradients), splat itself and the CUDA op
// registration.
#include <torch/library.h>

#include <cub/cub.cuh>

#include "cuda_common.cuh"

namespace nbf {
namespace cuda_detail {
// ------------------------------------------------------------------------------ kernel-major sort

// key of a slot: its row (image * N + kernel, or kernel alone when summing over images), or
// `rows` (sorted last) for an empty or out-of-range slot, and with prefix_only also for a slot
// after an empty or out-of-range one of its pixel (the renderer's occupied slots are a prefix;
// the backward ignores what follows a gap in caller-given indices).
__global__ void slot_keys(const int* __restrict__ indices, long long slots, long long per_image, int N, int K,
                          bool by_kernel, bool prefix_only, int rows, int* __restrict__ keys, int* __restrict__ values,
                          int* __restrict__ counts) {
  const long long e = blockIdx.x * (long long)blockDim.x + threadIdx.x;
  if (e >= slots) return;
  const int id = indices[e];
  bool ok = id >= 0 && id < N;
  if (prefix_only)
    for (long long f = e - e % K; ok && f < e; ++f) ok = indices[f] >= 0 && indices[f] < N;
  int key = rows;
  if (ok) key = by_kernel ? id : int(e / per_image) * N + id;
  keys[e] = key;
  values[e] = int(e);
  if (key < rows) atomicAdd(counts + key, 1);
}

Segments kernel_major_cuda(const at::Tensor& indices, int N, bool by_kernel, bool prefix_only, cudaStream_t stream) {
  const long long slots = indices.numel();
  const long long per_image = slots / std::max<int64_t>(indices.size(0), 1);
  const int rows = by_kernel ? N : int(indices.size(0) * N);
  TORCH_CHECK_VALUE(slots < INT_MAX && (long long)indices.size(0) * N < INT_MAX, "too many slots or kernels for int32");
  auto iopts = indices.options().dtype(at::kInt);
  at::Tensor keys = at::empty({slots}, iopts), vals = at::empty({slots}, iopts);
  at::Tensor keys_out = at::empty({slots}, iopts), vals_out = at::empty({slots}, iopts);
  at::Tensor counts = at::zeros({rows + 1}, iopts), offsets = at::empty({rows + 1}, iopts);
  const int threads = 256;
  if (slots > 0) {
    slot_keys<<<int((slots + threads - 1) / threads), threads, 0, stream>>>(
        indices.data_ptr<int>(), slots, per_image, N, int(indices.size(3)), by_kernel, prefix_only, rows,
        keys.data_ptr<int>(), vals.data_ptr<int>(), counts.data_ptr<int>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  int end_bit = 1;
  while ((1ll << end_bit) <= rows) ++end_bit;
  size_t sort_bytes = 0, scan_bytes = 0;
  cub::DeviceRadixSort::SortPairs(nullptr, sort_bytes, keys.data_ptr<int>(), keys_out.data_ptr<int>(),
                                  vals.data_ptr<int>(), vals_out.data_ptr<int>(), int(slots), 0, end_bit, stream);
  cub::DeviceScan::ExclusiveSum(nullptr, scan_bytes, counts.data_ptr<int>(), offsets.data_ptr<int>(), rows + 1, stream);
  at::Tensor temp = at::empty({int64_t(std::max(sort_bytes, scan_bytes)) + 1}, indices.options().dtype(at::kByte));
  if (slots > 0)
    C10_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(temp.data_ptr(), sort_bytes, keys.data_ptr<int>(),
                                                   keys_out.data_ptr<int>(), vals.data_ptr<int>(),
                                                   vals_out.data_ptr<int>(), int(slots), 0, end_bit, stream));
  C10_CUDA_CHECK(cub::DeviceScan::ExclusiveSum(temp.data_ptr(), scan_bytes, counts.data_ptr<int>(),
                                               offsets.data_ptr<int>(), rows + 1, stream));
  return {vals_out, offsets};
}

// One warp per row: sums over its slots of w * image_features[pixel] (channels across lanes),
// and of w. Rows are kernels (or image x kernel); slot order within a row is fixed.
__global__ void reduce_features(const int* __restrict__ values, const int* __restrict__ offsets, int rows, int K,
                                const float* __restrict__ weights, const float* __restrict__ img, int D,
                                float* __restrict__ sums, float* __restrict__ wsums) {
  const long long row = (blockIdx.x * (long long)blockDim.x + threadIdx.x) / 32;
  const int lane = threadIdx.x % 32;
  if (row >= rows) return;
  const int lo = offsets[row], hi = offsets[row + 1];
  for (int c0 = 0; c0 < D; c0 += 32 * 4) {
    float acc[4] = {0.f, 0.f, 0.f, 0.f};
    for (int e = lo; e < hi; ++e) {
      const int slot = values[e];
      const float wt = weights[slot];
      const float* f = img + (long long)(slot / K) * D;
#pragma unroll
      for (int u = 0; u < 4; ++u) {
        const int c = c0 + u * 32 + lane;
        if (c < D) acc[u] += wt * __ldg(f + c);
      }
    }
#pragma unroll
    for (int u = 0; u < 4; ++u) {
      const int c = c0 + u * 32 + lane;
      if (c < D) sums[row * D + c] = acc[u];
    }
  }
  if (wsums && lane == 0) {
    float t = 0.f;
    for (int e = lo; e < hi; ++e) t += weights[values[e]];
    wsums[row] = t;
  }
}

void launch_reduce_features(const Segments& seg, int rows, int K, const float* weights, const float* img, int D,
                            float* sums, float* wsums, cudaStream_t stream) {
  if (rows == 0) return;
  const int threads = 256;
  reduce_features<<<int((int64_t(rows) * 32 + threads - 1) / threads), threads, 0, stream>>>(
      seg.values.data_ptr<int>(), seg.offsets.data_ptr<int>(), rows, K, weights, img, D, sums, wsums);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}
}  // namespace cuda_detail

using namespace cuda_detail;

std::tuple<at::Tensor, at::Tensor> splat_forward_cuda(const at::Tensor& indices, const at::Tensor& weights,
                                                      const at::Tensor& image_features, int64_t num_kernels) {
  check_splat_inputs(indices, weights, image_features, num_kernels);
  check_cuda_inputs(weights);
  const c10::cuda::CUDAGuard guard(weights.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const int64_t b = indices.size(0), dim = image_features.size(3);
  // Every row is written by reduce_features (zero for a kernel no pixel selected).
  at::Tensor sums = at::empty({b, num_kernels, dim}, weights.options());
  at::Tensor wsums = at::empty({b, num_kernels}, weights.options());
  if (b == 0 || num_kernels == 0) return {sums, wsums};
  const Segments seg = kernel_major_cuda(indices, int(num_kernels), false, false, stream);
  const int rows = int(b * num_kernels);
  launch_reduce_features(seg, rows, int(indices.size(3)), weights.data_ptr<float>(), image_features.data_ptr<float>(),
                         int(dim), sums.data_ptr<float>(), wsums.data_ptr<float>(), stream);
  return {sums, wsums};
}
TORCH_LIBRARY_IMPL(nbf, CUDA, m) {
  m.impl("render_forward", &render_forward_cuda);
  m.impl("render_backward", &render_backward_cuda);
  m.impl("splat_forward", &splat_forward_cuda);
}

}  // namespace nbf

