// Declarations of the mesh rasterizer op (forward only; docs/data.md "The GPU engine"). The CPU
// and CUDA implementations register under TORCH_LIBRARY_IMPL(nbf, CPU|CUDA); the schema is in
// csrc/registration.cpp.
#pragma once

#include <ATen/ATen.h>

#include <optional>
#include <tuple>

namespace nbf {

using RasterOut = std::tuple<at::Tensor, at::Tensor, at::Tensor>;

// verts_px [B, V, 3] float32 (x_px, y_px, depth; pixel centres at integer coordinates),
// faces [F, 3] int64 (vertex indices, one topology for all B meshes), face_mask [B, F] bool or
// absent (faces to draw) -> face [B, H, W] int64 (-1 background), bary [B, H, W, 3] float32
// (perspective-correct barycentrics; 0 on background), depth [B, H, W] float32 (+inf on
// background). Per pixel the largest interpolated inverse depth wins, ties the highest face index.
// Faces with a vertex at depth <= 1e-6 or an index outside 0..V-1 are not drawn.
RasterOut rasterize_mesh_cpu(const at::Tensor& verts_px, const at::Tensor& faces, int64_t height, int64_t width,
                             const std::optional<at::Tensor>& face_mask);

// The CUDA twin, same shapes and the same bits: csrc/raster/raster_cuda.cu.
RasterOut rasterize_mesh_cuda(const at::Tensor& verts_px, const at::Tensor& faces, int64_t height, int64_t width,
                              const std::optional<at::Tensor>& face_mask);

// Shapes, dtypes and devices of the op's inputs (both backends).
inline void check_raster_inputs(const at::Tensor& verts_px, const at::Tensor& faces, int64_t height, int64_t width,
                                const std::optional<at::Tensor>& face_mask) {
  TORCH_CHECK_VALUE(verts_px.dim() == 3 && verts_px.size(2) == 3, "verts_px must be [B, V, 3], got ", verts_px.sizes());
  TORCH_CHECK_VALUE(verts_px.scalar_type() == at::kFloat, "verts_px must be float32, got ", verts_px.scalar_type());
  TORCH_CHECK_VALUE(faces.dim() == 2 && faces.size(1) == 3, "faces must be [F, 3], got ", faces.sizes());
  TORCH_CHECK_VALUE(faces.scalar_type() == at::kLong, "faces must be int64, got ", faces.scalar_type());
  // Face ids travel as f + 1 in the low 32 bits of the depth-test key.
  TORCH_CHECK_VALUE(faces.size(0) < (int64_t{1} << 31), "faces must have fewer than 2^31 rows");
  TORCH_CHECK_VALUE(height > 0 && width > 0 && height < (1 << 24) && width < (1 << 24),
                    "height and width must be in 1..2^24-1, got ", height, "x", width);
  TORCH_CHECK_VALUE(faces.device() == verts_px.device(), "faces must be on the device of verts_px");
  TORCH_CHECK_VALUE(verts_px.is_contiguous() && faces.is_contiguous(), "verts_px and faces must be contiguous");
  if (face_mask.has_value() && face_mask->defined()) {
    TORCH_CHECK_VALUE(face_mask->dim() == 2 && face_mask->size(0) == verts_px.size(0) &&
                          face_mask->size(1) == faces.size(0),
                      "face_mask must be [B, F], got ", face_mask->sizes());
    TORCH_CHECK_VALUE(face_mask->scalar_type() == at::kBool, "face_mask must be bool");
    TORCH_CHECK_VALUE(face_mask->device() == verts_px.device(), "face_mask must be on the device of verts_px");
    TORCH_CHECK_VALUE(face_mask->is_contiguous(), "face_mask must be contiguous");
  }
}

}  // namespace nbf
