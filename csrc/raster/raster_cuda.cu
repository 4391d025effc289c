// CUDA backend of rasterize_mesh (raster.h), the same bits as the CPU twin. Kernel 1: one thread
// per (image, face) computes the face's table and, for each pixel centre inside it, atomicMax-es
// the 64-bit depth-test key (raster_math.h) into a [B, H, W] buffer: the largest key is the
// nearest face, ties the highest face id, whatever order the threads run in. Kernel 2: one thread
// per pixel decodes the winner and evaluates it again at that pixel.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cstdint>

#include "raster.h"
#include "raster_math.h"

namespace nbf {
namespace {

constexpr int kThreads = 256;

__global__ void draw_faces_kernel(const float* __restrict__ verts, int64_t num_verts,
                                  const int64_t* __restrict__ faces, int64_t num_faces,
                                  const bool* __restrict__ mask, int64_t batch, int32_t height, int32_t width,
                                  unsigned long long* __restrict__ keys) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= batch * num_faces) return;
  const int64_t b = i / num_faces, f = i - b * num_faces;
  if (mask != nullptr && !mask[i]) return;
  raster::FaceTable t;
  if (!raster::face_table(verts + b * num_verts * 3, num_verts, faces + 3 * f, height, width, t)) return;
  unsigned long long* img = keys + b * int64_t{height} * width;
  for (int32_t py = t.y0; py < t.y0 + t.bh; ++py) {
    for (int32_t px = t.x0; px < t.x0 + t.bw; ++px) {
      float w[3], iz;
      if (!raster::pixel_weights(t, px, py, w, iz)) continue;
      const unsigned long long k = raster::depth_key(iz, f);
      unsigned long long* slot = img + int64_t{py} * width + px;
      if (*slot < k) atomicMax(slot, k);  // the read skips most atomics of hidden faces
    }
  }
}

__global__ void resolve_kernel(const float* __restrict__ verts, int64_t num_verts, const int64_t* __restrict__ faces,
                               const unsigned long long* __restrict__ keys, int64_t batch, int32_t height,
                               int32_t width, int64_t* __restrict__ face_out, float* __restrict__ bary_out,
                               float* __restrict__ depth_out) {
  const int64_t pixels = int64_t{height} * width;
  const int64_t p = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (p >= batch * pixels) return;
  const unsigned long long k = keys[p];
  if (k == 0) {
    face_out[p] = -1;
    bary_out[3 * p] = bary_out[3 * p + 1] = bary_out[3 * p + 2] = 0.f;
    depth_out[p] = __int_as_float(0x7f800000);  // +inf
    return;
  }
  const int64_t b = p / pixels, q = p - b * pixels;
  const int64_t f = static_cast<int64_t>(k & 0xffffffffull) - 1;
  raster::FaceTable t;
  raster::face_table(verts + b * num_verts * 3, num_verts, faces + 3 * f, height, width, t);
  float w[3] = {0.f, 0.f, 0.f}, iz = 1.f;  // the winner's centre is inside: always set
  raster::pixel_weights(t, static_cast<int32_t>(q % width), static_cast<int32_t>(q / width), w, iz);
  face_out[p] = f;
  for (int i = 0; i < 3; ++i) bary_out[3 * p + i] = raster::div(w[i], iz);
  depth_out[p] = raster::div(1.f, iz);
}

}  // namespace

RasterOut rasterize_mesh_cuda(const at::Tensor& verts_px, const at::Tensor& faces, int64_t height, int64_t width,
                              const std::optional<at::Tensor>& face_mask) {
  check_raster_inputs(verts_px, faces, height, width, face_mask);
  const c10::cuda::CUDAGuard guard(verts_px.device());
  const int64_t B = verts_px.size(0), V = verts_px.size(1), F = faces.size(0);
  const bool has_mask = face_mask.has_value() && face_mask->defined();
  at::Tensor keys = at::zeros({B, height, width}, verts_px.options().dtype(at::kLong));
  at::Tensor face = at::empty({B, height, width}, verts_px.options().dtype(at::kLong));
  at::Tensor bary = at::empty({B, height, width, 3}, verts_px.options());
  at::Tensor depth = at::empty({B, height, width}, verts_px.options());
  if (B == 0) return {face, bary, depth};
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  auto* key_ptr = reinterpret_cast<unsigned long long*>(keys.data_ptr<int64_t>());
  const int32_t h = static_cast<int32_t>(height), w = static_cast<int32_t>(width);
  if (F > 0) {
    const int64_t n = B * F;
    draw_faces_kernel<<<static_cast<unsigned>((n + kThreads - 1) / kThreads), kThreads, 0, stream>>>(
        verts_px.data_ptr<float>(), V, faces.data_ptr<int64_t>(), F,
        has_mask ? face_mask->data_ptr<bool>() : nullptr, B, h, w, key_ptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  const int64_t n = B * height * width;
  resolve_kernel<<<static_cast<unsigned>((n + kThreads - 1) / kThreads), kThreads, 0, stream>>>(
      verts_px.data_ptr<float>(), V, faces.data_ptr<int64_t>(), key_ptr, B, h, w, face.data_ptr<int64_t>(),
      bary.data_ptr<float>(), depth.data_ptr<float>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {face, bary, depth};
}

TORCH_LIBRARY_IMPL(nbf, CUDA, m) { m.impl("rasterize_mesh", &rasterize_mesh_cuda); }

}  // namespace nbf
