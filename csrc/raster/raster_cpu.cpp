// CPU backend of rasterize_mesh (raster.h): one task per image. Each image's faces are drawn in
// order into a z-buffer of 64-bit keys (raster_math.h: inverse depth, then face id), and each
// pixel's winner is evaluated again at the end, as the CUDA backend does. Serial per image, so
// the result does not depend on the number of threads.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>
#include <vector>

#include "raster.h"
#include "raster_math.h"

namespace nbf {
namespace {

void rasterize_image(const float* verts, int64_t num_verts, const int64_t* faces, int64_t num_faces,
                     const bool* mask, int32_t height, int32_t width, int64_t* face_out, float* bary_out,
                     float* depth_out, std::vector<uint64_t>& keys, std::vector<raster::FaceTable>& tables) {
  const int64_t pixels = int64_t{height} * width;
  keys.assign(pixels, 0);
  tables.resize(num_faces);
  for (int64_t f = 0; f < num_faces; ++f) {
    if (mask != nullptr && !mask[f]) continue;
    raster::FaceTable& t = tables[f];
    if (!raster::face_table(verts, num_verts, faces + 3 * f, height, width, t)) continue;
    for (int32_t py = t.y0; py < t.y0 + t.bh; ++py) {
      for (int32_t px = t.x0; px < t.x0 + t.bw; ++px) {
        float w[3], iz;
        if (!raster::pixel_weights(t, px, py, w, iz)) continue;
        uint64_t& k = keys[int64_t{py} * width + px];
        k = std::max(k, raster::depth_key(iz, f));
      }
    }
  }
  for (int64_t p = 0; p < pixels; ++p) {
    const uint64_t k = keys[p];
    if (k == 0) {
      face_out[p] = -1;
      bary_out[3 * p] = bary_out[3 * p + 1] = bary_out[3 * p + 2] = 0.f;
      depth_out[p] = std::numeric_limits<float>::infinity();
      continue;
    }
    const int64_t f = static_cast<int64_t>(k & 0xffffffffu) - 1;
    float w[3] = {0.f, 0.f, 0.f}, iz = 1.f;  // the winner's centre is inside: always set
    raster::pixel_weights(tables[f], static_cast<int32_t>(p % width), static_cast<int32_t>(p / width), w, iz);
    face_out[p] = f;
    for (int i = 0; i < 3; ++i) bary_out[3 * p + i] = raster::div(w[i], iz);
    depth_out[p] = raster::div(1.f, iz);
  }
}

}  // namespace

RasterOut rasterize_mesh_cpu(const at::Tensor& verts_px, const at::Tensor& faces, int64_t height, int64_t width,
                             const std::optional<at::Tensor>& face_mask) {
  check_raster_inputs(verts_px, faces, height, width, face_mask);
  const int64_t B = verts_px.size(0), V = verts_px.size(1), F = faces.size(0);
  at::Tensor face = at::empty({B, height, width}, verts_px.options().dtype(at::kLong));
  at::Tensor bary = at::empty({B, height, width, 3}, verts_px.options());
  at::Tensor depth = at::empty({B, height, width}, verts_px.options());
  const bool has_mask = face_mask.has_value() && face_mask->defined();
  const float* v = verts_px.data_ptr<float>();
  const int64_t* fc = faces.data_ptr<int64_t>();
  const bool* m = has_mask ? face_mask->data_ptr<bool>() : nullptr;
  int64_t* fo = face.data_ptr<int64_t>();
  float* bo = bary.data_ptr<float>();
  float* dp = depth.data_ptr<float>();
  const int64_t pixels = height * width;
  at::parallel_for(0, B, 1, [&](int64_t lo, int64_t hi) {
    std::vector<uint64_t> keys;
    std::vector<raster::FaceTable> tables;
    for (int64_t b = lo; b < hi; ++b) {
      rasterize_image(v + b * V * 3, V, fc, F, m == nullptr ? nullptr : m + b * F, static_cast<int32_t>(height),
                      static_cast<int32_t>(width), fo + b * pixels, bo + b * pixels * 3, dp + b * pixels, keys,
                      tables);
    }
  });
  return {face, bary, depth};
}

TORCH_LIBRARY_IMPL(nbf, CPU, m) { m.impl("rasterize_mesh", &rasterize_mesh_cpu); }

}  // namespace nbf
