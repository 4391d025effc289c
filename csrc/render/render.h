// Declarations of the renderer ops (docs/renderer.md). The CPU and CUDA implementations register
// under TORCH_LIBRARY_IMPL(nbf, CPU|CUDA); schemas are in csrc/registration.cpp.
#pragma once

#include <ATen/ATen.h>

#include <optional>
#include <tuple>

namespace nbf {

using RenderForwardOut = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

// means [B, N, 3], precisions [B, N, 3, 3], features [N, D] or [B, N, D], intrinsics [B, 4]
// -> features_out [B, H, W, D], weights [B, H, W, K], indices [B, H, W, K] int32 (-1 empty), and
// the backend's state for the backward (registration.cpp; empty on the CPU)
RenderForwardOut render_forward_cpu(
    const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features, const at::Tensor& intrinsics,
    int64_t height, int64_t width, int64_t max_kernels, double cutoff, double near, double absorptivity,
    int64_t tile_size, bool binning);

// indices and weights [B, H, W, K]: the forward's outputs, unchanged (the CUDA backend reads the
// weights rather than recomputing them, the CPU backend recomputes them, so weights that do not
// belong to the indices give backend-dependent results); grad_features_out [B, H, W, D] and grad_weights
// [B, H, W, K] (either may be absent) -> grad_means [B, N, 3], grad_precisions [B, N, 3, 3]
// (symmetric), grad_features (shape of features). A gradient not asked for is an empty tensor.
std::tuple<at::Tensor, at::Tensor, at::Tensor> render_backward_cpu(
    const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features, const at::Tensor& intrinsics,
    const at::Tensor& indices, const at::Tensor& weights, const std::optional<at::Tensor>& grad_features_out,
    const std::optional<at::Tensor>& grad_weights, double absorptivity, bool features_grad, bool means_grad, bool precisions_grad,
    bool deterministic, const std::optional<at::Tensor>& packed, const std::optional<at::Tensor>& tile_order);

// indices [B, H, W, K] int32, weights [B, H, W, K], image_features [B, H, W, D]
// -> sums [B, N, D], weight_sums [B, N]
std::tuple<at::Tensor, at::Tensor> splat_forward_cpu(const at::Tensor& indices, const at::Tensor& weights,
                                                     const at::Tensor& image_features, int64_t num_kernels);

// The CUDA twins (float32), same shapes: csrc/render/render_cuda_*.cu.
RenderForwardOut render_forward_cuda(
    const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features, const at::Tensor& intrinsics,
    int64_t height, int64_t width, int64_t max_kernels, double cutoff, double near, double absorptivity,
    int64_t tile_size, bool binning);
std::tuple<at::Tensor, at::Tensor, at::Tensor> render_backward_cuda(
    const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features, const at::Tensor& intrinsics,
    const at::Tensor& indices, const at::Tensor& weights, const std::optional<at::Tensor>& grad_features_out,
    const std::optional<at::Tensor>& grad_weights, double absorptivity, bool features_grad, bool means_grad, bool precisions_grad,
    bool deterministic, const std::optional<at::Tensor>& packed, const std::optional<at::Tensor>& tile_order);
std::tuple<at::Tensor, at::Tensor> splat_forward_cuda(const at::Tensor& indices, const at::Tensor& weights,
                                                      const at::Tensor& image_features, int64_t num_kernels);

// feature_moments (moments_cpu.cpp, moments_cuda.cu): indices, weights [B, H, W, K] (a render's
// slots), features [N, O, D], target [B, H, W, D] -> dot, sqnorm [B, H, W, O] of the rendered
// blocks Φ_o = Σ_s w_s features[k_s, o]; the backward gives the gradient of the weights alone.
std::tuple<at::Tensor, at::Tensor> feature_moments_forward_cpu(const at::Tensor& indices, const at::Tensor& weights,
                                                               const at::Tensor& features, const at::Tensor& target);
at::Tensor feature_moments_backward_cpu(const at::Tensor& indices, const at::Tensor& weights,
                                        const at::Tensor& features, const at::Tensor& target,
                                        const std::optional<at::Tensor>& grad_dot,
                                        const std::optional<at::Tensor>& grad_sq);
std::tuple<at::Tensor, at::Tensor> feature_moments_forward_cuda(const at::Tensor& indices, const at::Tensor& weights,
                                                                const at::Tensor& features, const at::Tensor& target);
at::Tensor feature_moments_backward_cuda(const at::Tensor& indices, const at::Tensor& weights,
                                         const at::Tensor& features, const at::Tensor& target,
                                         const std::optional<at::Tensor>& grad_dot,
                                         const std::optional<at::Tensor>& grad_sq);

}  // namespace nbf
