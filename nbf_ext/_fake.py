"""Fake (meta) implementations of the nbf ops: output shapes and dtypes without computing, so
that torch.compile can trace and torch.library.opcheck can check functions that call them."""

import torch


@torch.library.register_fake("nbf::render_forward")
def _render_forward_fake(means, precisions, features, intrinsics, height, width, max_kernels, cutoff, near,
                         absorptivity, tile_size, binning):
    b = means.shape[0]
    dim = features.shape[-1]
    out_f = means.new_empty((b, height, width, dim))
    out_w = means.new_empty((b, height, width, max_kernels))
    out_i = means.new_empty((b, height, width, max_kernels), dtype=torch.int32)
    # The backend's state for the backward (csrc/registration.cpp): on CUDA the packed kernels
    # (12 floats each) and the order of the 16x16 tiles; nothing on the CPU.
    if means.device.type == "cuda":
        tiles = b * ((height + 15) // 16) * ((width + 15) // 16)
        packed = means.new_empty((b, means.shape[1], 12), dtype=torch.float32)
        order = means.new_empty((tiles,), dtype=torch.int32)
    else:
        packed = means.new_empty((0,), dtype=torch.float32)
        order = means.new_empty((0,), dtype=torch.int32)
    return out_f, out_w, out_i, packed, order


@torch.library.register_fake("nbf::render_backward")
def _render_backward_fake(means, precisions, features, intrinsics, indices, weights, grad_features_out, grad_weights,
                          absorptivity, features_grad, means_grad, precisions_grad, deterministic, packed=None,
                          tile_order=None):
    g_means = torch.empty_like(means) if means_grad else means.new_empty((0,))
    g_prec = torch.empty_like(precisions) if precisions_grad else means.new_empty((0,))
    g_feat = torch.empty_like(features) if features_grad else means.new_empty((0,))
    return g_means, g_prec, g_feat


@torch.library.register_fake("nbf::splat_forward")
def _splat_forward_fake(indices, weights, image_features, num_kernels):
    b = indices.shape[0]
    dim = image_features.shape[-1]
    return weights.new_empty((b, num_kernels, dim)), weights.new_empty((b, num_kernels))


@torch.library.register_fake("nbf::feature_moments_forward")
def _feature_moments_forward_fake(indices, weights, features, target):
    shape = (*indices.shape[:3], features.shape[1])
    return weights.new_empty(shape), weights.new_empty(shape)


@torch.library.register_fake("nbf::feature_moments_backward")
def _feature_moments_backward_fake(indices, weights, features, target, grad_dot, grad_sqnorm):
    return torch.empty_like(weights)


@torch.library.register_fake("nbf::rasterize_mesh")
def _rasterize_mesh_fake(verts_px, faces, height, width, face_mask=None):
    b = verts_px.shape[0]
    return (verts_px.new_empty((b, height, width), dtype=torch.int64), verts_px.new_empty((b, height, width, 3)),
            verts_px.new_empty((b, height, width)))
