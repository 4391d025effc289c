// Schemas of the nbf ops. Implementations register per backend (render_cpu.cpp, render_cuda.cu,
// raster_cpu.cpp, raster_cuda.cu);
// fake (meta) implementations for torch.compile live in nbf_ext/_fake.py.
// render_forward's last two outputs are the backend's working state for render_backward (CUDA:
// the packed kernels [B, N, 12] float32 and the tile order [B * tiles] int32, a permutation; CPU:
// empty), which takes them back as `packed` and `tile_order` to skip recomputing them (absent:
// recomputed). They are the forward's own outputs or nothing: other values give wrong gradients.
#include <torch/library.h>

namespace nbf {
namespace {
bool built_with_cuda() {
#ifdef NBF_WITH_CUDA
  return true;
#else
  return false;
#endif
}
}  // namespace

TORCH_LIBRARY(nbf, m) {
  m.def(
      "render_forward(Tensor means, Tensor precisions, Tensor features, Tensor intrinsics, int height, int width, "
      "int max_kernels, float cutoff, float near, float absorptivity, int tile_size, bool binning) "
      "-> (Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "render_backward(Tensor means, Tensor precisions, Tensor features, Tensor intrinsics, Tensor indices, "
      "Tensor weights, Tensor? grad_features_out, Tensor? grad_weights, float absorptivity, bool features_grad, bool means_grad, "
      "bool precisions_grad, bool deterministic, Tensor? packed=None, Tensor? tile_order=None) -> (Tensor, Tensor, Tensor)");
  m.def("splat_forward(Tensor indices, Tensor weights, Tensor image_features, int num_kernels) -> (Tensor, Tensor)");
  m.def("feature_moments_forward(Tensor indices, Tensor weights, Tensor features, Tensor target) -> (Tensor, Tensor)");
  m.def(
      "feature_moments_backward(Tensor indices, Tensor weights, Tensor features, Tensor target, Tensor? grad_dot, "
      "Tensor? grad_sqnorm) -> Tensor");
  // Forward only (csrc/raster/raster.h): face [B, H, W] int64, bary [B, H, W, 3], depth [B, H, W].
  m.def("rasterize_mesh(Tensor verts_px, Tensor faces, int height, int width, Tensor? face_mask=None) -> (Tensor, Tensor, Tensor)");
  m.def("built_with_cuda() -> bool", &built_with_cuda);
}

}  // namespace nbf
