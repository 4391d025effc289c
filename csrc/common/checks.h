// Input checks shared by the CPU and CUDA launchers. The public Python wrappers validate first
// and raise ValueError with the offending shape; these guard direct torch.ops.nbf.* calls, so
// that no kernel ever reads or writes out of bounds. TORCH_CHECK_VALUE raises ValueError.
#pragma once

#include <ATen/ATen.h>

#include "macros.h"

#include <optional>
#include <utility>
#include <vector>

#define NBF_CHECK_FLOAT(x) \
  TORCH_CHECK_VALUE((x).scalar_type() == at::kFloat || (x).scalar_type() == at::kDouble, #x " must be float32 or float64, got ", (x).scalar_type())
#define NBF_CHECK_CONTIGUOUS(x) TORCH_CHECK_VALUE((x).is_contiguous(), #x " must be contiguous")
#define NBF_CHECK_DIM(x, d) TORCH_CHECK_VALUE((x).dim() == (d), #x " must have ", d, " dims, got shape ", (x).sizes())

namespace nbf {

// Shapes and dtypes of the render op's tensor inputs; returns D (feature dimension).
inline int64_t check_render_inputs(const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features,
                                   const at::Tensor& intrinsics) {
  NBF_CHECK_DIM(means, 3);
  NBF_CHECK_FLOAT(means);
  const int64_t b = means.size(0), n = means.size(1);
  TORCH_CHECK_VALUE(means.size(2) == 3, "means must be [B, N, 3], got ", means.sizes());
  TORCH_CHECK_VALUE(precisions.dim() == 4 && precisions.size(0) == b && precisions.size(1) == n &&
                        precisions.size(2) == 3 && precisions.size(3) == 3,
                    "precisions must be [B, N, 3, 3], got ", precisions.sizes());
  TORCH_CHECK_VALUE((features.dim() == 2 && features.size(0) == n) ||
                        (features.dim() == 3 && features.size(0) == b && features.size(1) == n),
                    "features must be [N, D] or [B, N, D], got ", features.sizes());
  TORCH_CHECK_VALUE(intrinsics.dim() == 2 && intrinsics.size(0) == b && intrinsics.size(1) == 4,
                    "intrinsics must be [B, 4], got ", intrinsics.sizes());
  for (const at::Tensor* t : {&precisions, &features, &intrinsics}) {
    TORCH_CHECK_VALUE(t->scalar_type() == means.scalar_type(), "all render inputs must share the dtype of means");
    TORCH_CHECK_VALUE(t->device() == means.device(), "all render inputs must be on the device of means");
    NBF_CHECK_CONTIGUOUS(*t);
  }
  NBF_CHECK_CONTIGUOUS(means);
  return features.size(-1);
}

inline void check_render_sizes(int64_t height, int64_t width, int64_t k, double cutoff) {
  TORCH_CHECK_VALUE(height > 0 && width > 0, "image size must be positive, got ", height, "x", width);
  TORCH_CHECK_VALUE(k >= 1 && k <= 32, "max_kernels_per_pixel must be in 1..32, got ", k);
  TORCH_CHECK_VALUE(cutoff > 0, "cutoff must be > 0, got ", cutoff);
}

// indices [B, H, W, K] int32 on `device`, K in 1..32 (per-pixel arrays hold at most 32 slots).
inline void check_slots(const at::Tensor& indices, int64_t b, int64_t h, int64_t w, const at::Device& device) {
  TORCH_CHECK_VALUE(indices.dim() == 4 && indices.size(0) == b && indices.size(1) == h && indices.size(2) == w,
                    "indices must be [B, H, W, K] matching the image, got ", indices.sizes());
  TORCH_CHECK_VALUE(indices.size(3) >= 1 && indices.size(3) <= kMaxSlots, "indices must have K in 1..", kMaxSlots,
                    " slots, got ", indices.size(3));
  TORCH_CHECK_VALUE(indices.scalar_type() == at::kInt, "indices must be int32");
  TORCH_CHECK_VALUE(indices.device() == device, "indices must be on ", device, ", got ", indices.device());
  NBF_CHECK_CONTIGUOUS(indices);
}

// The forward's slot weights [B, H, W, K] handed to the backward with its indices.
inline void check_slot_weights(const at::Tensor& weights, const at::Tensor& indices, const at::Tensor& reference) {
  TORCH_CHECK_VALUE(weights.sizes() == indices.sizes(), "weights must have the shape of indices, got ",
                    weights.sizes());
  TORCH_CHECK_VALUE(weights.device() == reference.device() && weights.scalar_type() == reference.scalar_type(),
                    "weights must be ", reference.scalar_type(), " on ", reference.device());
  NBF_CHECK_CONTIGUOUS(weights);
}

// The render backward's optional cotangents [B, H, W, D] and [B, H, W, K]; returns which are given.
inline std::pair<bool, bool> check_render_cotangents(const std::optional<at::Tensor>& grad_features_out,
                                                     const std::optional<at::Tensor>& grad_weights,
                                                     const at::Tensor& indices, int64_t dim,
                                                     const at::Tensor& reference) {
  const bool has_gf = grad_features_out.has_value() && grad_features_out->defined();
  const bool has_gw = grad_weights.has_value() && grad_weights->defined();
  if (has_gf) {
    TORCH_CHECK_VALUE(grad_features_out->sizes() == at::IntArrayRef({indices.size(0), indices.size(1), indices.size(2), dim}),
                      "grad_features_out must be [B, H, W, D], got ", grad_features_out->sizes());
    NBF_CHECK_CONTIGUOUS(*grad_features_out);
  }
  if (has_gw) {
    TORCH_CHECK_VALUE(grad_weights->sizes() == indices.sizes(), "grad_weights must be [B, H, W, K], got ",
                      grad_weights->sizes());
    NBF_CHECK_CONTIGUOUS(*grad_weights);
  }
  for (const std::optional<at::Tensor>* g : {&grad_features_out, &grad_weights}) {
    if (!(g->has_value() && (*g)->defined())) continue;
    TORCH_CHECK_VALUE((*g)->device() == reference.device() && (*g)->scalar_type() == reference.scalar_type(),
                      "cotangents must be ", reference.scalar_type(), " on ", reference.device());
  }
  return {has_gf, has_gw};
}

// splat's inputs: indices [B, H, W, K] int32, weights [B, H, W, K], image_features [B, H, W, D].
inline void check_splat_inputs(const at::Tensor& indices, const at::Tensor& weights, const at::Tensor& image_features,
                               int64_t num_kernels) {
  check_slots(indices, indices.size(0), indices.size(1), indices.size(2), weights.device());
  NBF_CHECK_FLOAT(weights);
  TORCH_CHECK_VALUE(image_features.device() == weights.device(), "image_features must be on the device of weights");
  TORCH_CHECK_VALUE(weights.sizes() == indices.sizes(), "weights must have the shape of indices");
  TORCH_CHECK_VALUE(image_features.dim() == 4 && image_features.size(0) == indices.size(0) &&
                        image_features.size(1) == indices.size(1) && image_features.size(2) == indices.size(2),
                    "image_features must be [B, H, W, D]");
  TORCH_CHECK_VALUE(image_features.scalar_type() == weights.scalar_type(), "image_features must share weights' dtype");
  NBF_CHECK_CONTIGUOUS(weights);
  NBF_CHECK_CONTIGUOUS(image_features);
  TORCH_CHECK_VALUE(num_kernels >= 0, "num_kernels must be >= 0");
}

// feature_moments' inputs: indices [B, H, W, K] int32, weights [B, H, W, K], features [N, O, D]
// (the bank: O blocks of D per kernel), target [B, H, W, D], one dtype and device.
inline void check_moments_inputs(const at::Tensor& indices, const at::Tensor& weights, const at::Tensor& features,
                                 const at::Tensor& target) {
  TORCH_CHECK_VALUE(indices.dim() == 4, "indices must be [B, H, W, K], got ", indices.sizes());
  check_slots(indices, indices.size(0), indices.size(1), indices.size(2), weights.device());
  NBF_CHECK_FLOAT(weights);
  TORCH_CHECK_VALUE(weights.sizes() == indices.sizes(), "weights must have the shape of indices, got ", weights.sizes());
  TORCH_CHECK_VALUE(features.dim() == 3, "features must be [N, O, D], got ", features.sizes());
  TORCH_CHECK_VALUE(target.dim() == 4 && target.size(0) == indices.size(0) && target.size(1) == indices.size(1) &&
                        target.size(2) == indices.size(2) && target.size(3) == features.size(2),
                    "target must be [B, H, W, D] with D = ", features.size(2), ", got ", target.sizes());
  for (const at::Tensor* t : {&features, &target}) {
    TORCH_CHECK_VALUE(t->scalar_type() == weights.scalar_type() && t->device() == weights.device(),
                      "features and target must share the dtype and device of weights");
    NBF_CHECK_CONTIGUOUS(*t);
  }
  NBF_CHECK_CONTIGUOUS(weights);
}

// feature_moments' optional cotangents [B, H, W, O]; returns which are given.
inline std::pair<bool, bool> check_moments_cotangents(const std::optional<at::Tensor>& grad_dot,
                                                      const std::optional<at::Tensor>& grad_sq,
                                                      const at::Tensor& indices, int64_t blocks,
                                                      const at::Tensor& reference) {
  const std::vector<int64_t> want{indices.size(0), indices.size(1), indices.size(2), blocks};
  bool given[2] = {false, false};
  const std::optional<at::Tensor>* gs[2] = {&grad_dot, &grad_sq};
  for (int i = 0; i < 2; ++i) {
    const std::optional<at::Tensor>& g = *gs[i];
    if (!(g.has_value() && g->defined())) continue;
    TORCH_CHECK_VALUE(g->sizes() == at::IntArrayRef(want), "moment cotangents must be [B, H, W, O], got ", g->sizes());
    TORCH_CHECK_VALUE(g->device() == reference.device() && g->scalar_type() == reference.scalar_type(),
                      "moment cotangents must be ", reference.scalar_type(), " on ", reference.device());
    NBF_CHECK_CONTIGUOUS(*g);
    given[i] = true;
  }
  return {given[0], given[1]};
}

}  // namespace nbf
