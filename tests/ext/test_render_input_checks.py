"""Input checks of nbf_ext.render / splat: odd or malformed calls as a new user might make them.

Each bad call must raise a ValueError that names the argument, before any kernel runs or
anything large is allocated; each odd but meaningful call must give the documented result
(docs/renderer.md). The compiled ops and the pure-PyTorch reference share the checks.
"""

import math

import numpy as np
import pytest
import torch

import nbf_ext

B, N, D, H, W = 2, 5, 3, 6, 7
SQRT_E = math.exp(0.5)


def args(**change):
    gen = torch.Generator().manual_seed(0)
    kw = dict(
        means=torch.tensor([0.0, 0.0, 3.0]) + 0.1 * torch.randn(B, N, 3, generator=gen),
        precisions=(50 * torch.eye(3)).expand(B, N, 3, 3).clone(),
        features=torch.randn(N, D, generator=gen),
        intrinsics=torch.tensor([[5.0, 5.0, 3.0, 3.0]]).repeat(B, 1),
        image_size=(H, W),
    )
    kw.update(change)
    return kw


def both_raise(match, **change):
    for fn in (nbf_ext.render, nbf_ext.render_reference):
        with pytest.raises(ValueError, match=match):
            fn(**args(**change))


def intrinsics_with(row, col, value):
    intr = args()["intrinsics"].clone()
    intr[row, col] = value
    return intr


@pytest.mark.parametrize("size", [(8.5, 7), (8.0, 7), (True, 7), "67", (6,), (6, 7, 1), 6, None])
def test_image_size_must_be_a_pair_of_ints(size):
    # 8.5 used to be truncated to 8, and "67" read as (6, 7).
    both_raise(r"image_size must be a pair \(H, W\) of ints", image_size=size)


def test_integer_image_sizes_of_other_types_are_the_int_result():
    want = nbf_ext.render(**args())
    for size in [np.array([H, W]), torch.tensor([H, W]), torch.Size([H, W]), (np.int32(H), np.int64(W))]:
        got = nbf_ext.render(**args(image_size=size))
        assert all(torch.equal(a, b) for a, b in zip(got, want))


@pytest.mark.parametrize("size,batch,k,match", [
    ((10**6, 10**6), B, 10, "pixel slots"),  # used to die in the allocator (24 TB)
    ((46341, 46341), 1, 1, "pixel slots"),  # 2147488281 slots: just over int32
    ((1, 2_000_000), 1, 1, "sides of at most"),  # a CUDA grid row count past 65535 tiles
])
def test_images_too_large_to_index_are_refused_before_allocation(size, batch, k, match):
    kw = args(image_size=size)
    kw["means"], kw["precisions"], kw["intrinsics"] = kw["means"][:batch], kw["precisions"][:batch], kw["intrinsics"][:batch]
    for fn in (nbf_ext.render, nbf_ext.render_reference):
        with pytest.raises(ValueError, match=f"image_size.*{match}"):
            fn(**kw, max_kernels_per_pixel=k)


def test_more_kernel_rows_than_int32_are_refused():
    # Expanded views: no memory behind them, so the check must fire before any use.
    b, n = 2**16, 2**15 + 1  # B * N = 2^31 + 2^16
    means = torch.zeros(1, 1, 3).expand(b, n, 3)
    prec = torch.eye(3).expand(b, n, 3, 3)
    with pytest.raises(ValueError, match=r"means must have shape \(B, N, 3\) with B \* N <= 2147483647"):
        nbf_ext.render(means, prec, torch.zeros(1, 1).expand(n, 1), torch.ones(1, 4).expand(b, 4), (1, 1))


@pytest.mark.parametrize("row,col,value", [
    (0, 0, math.nan), (0, 1, math.inf), (0, 0, 0.0), (1, 1, -5.0), (1, 0, -math.inf),
])
def test_focal_lengths_must_be_finite_and_positive(row, col, value):
    # NaN or zero focal lengths used to render an empty image; a negative one, a mirrored image.
    both_raise(rf"intrinsics must have finite fx, fy > 0, got .* in image {row}",
               intrinsics=intrinsics_with(row, col, value))


@pytest.mark.parametrize("col,value", [(2, math.nan), (3, math.inf), (2, -math.inf)])
def test_principal_point_must_be_finite(col, value):
    both_raise(r"intrinsics must have finite cx, cy, got .* in image 1", intrinsics=intrinsics_with(1, col, value))


def test_intrinsics_are_read_again_after_an_in_place_change():
    intr = args()["intrinsics"].clone()
    nbf_ext.render(**args(intrinsics=intr))
    intr[0, 0] = math.nan
    both_raise("intrinsics must have finite fx", intrinsics=intr)


@pytest.mark.cuda
@pytest.mark.skipif(not (torch.cuda.is_available() and nbf_ext.has_cuda_kernels()), reason="needs CUDA kernels")
def test_cuda_intrinsics_are_read_again_after_an_in_place_change():
    # On CUDA a tensor found valid is not read again while unchanged (a read waits for the GPU).
    kw = {k: v.cuda() if torch.is_tensor(v) else v for k, v in args().items()}
    first = nbf_ext.render(**kw)
    again = nbf_ext.render(**kw)  # the cached path
    assert torch.equal(first.weights, again.weights)
    kw["intrinsics"][1, 1] = 0.0
    with pytest.raises(ValueError, match="intrinsics must have finite fx, fy > 0, got .* in image 1"):
        nbf_ext.render(**kw)


def test_intrinsics_requiring_grad_are_refused_while_grad_is_on():
    # The kernels give the camera no gradient; the reference would. Refuse instead of differing.
    intr = args()["intrinsics"].requires_grad_()
    both_raise("intrinsics must not require grad", intrinsics=intr)
    with torch.no_grad():
        out = nbf_ext.render(**args(intrinsics=intr))
    assert torch.equal(out.weights, nbf_ext.render(**args()).weights)


@pytest.mark.parametrize("value", [-1.0, -1e-9, math.nan, math.inf, "1", torch.tensor(1.0), True, None])
def test_absorptivity_must_be_a_finite_number_at_least_zero(value):
    # A negative absorptivity used to give transmittance above 1 (weights up to 15 here).
    both_raise("absorptivity must be a finite number >= 0", absorptivity=value)


def test_zero_absorptivity_means_no_occlusion():
    # Two kernels on the optical axis, seen through their centres (q = 0): without absorption
    # each weighs e^{-q} e^{0.5} = e^{0.5}; with absorptivity 1 the far one is dimmed.
    means = torch.tensor([[[0.0, 0.0, 3.0], [0.0, 0.0, 4.0]]])
    kw = dict(means=means, precisions=(50 * torch.eye(3)).expand(1, 2, 3, 3), features=torch.ones(2, 1),
              intrinsics=torch.tensor([[5.0, 5.0, 3.0, 3.0]]), image_size=(H, W), max_kernels_per_pixel=2)
    for fn in (nbf_ext.render, nbf_ext.render_reference):
        w0 = fn(**kw, absorptivity=0.0).weights[0, 3, 3]
        torch.testing.assert_close(w0, torch.full((2,), SQRT_E), rtol=1e-6, atol=0)  # float32 rounding
        w1 = fn(**kw).weights[0, 3, 3]
        assert w1[0] < SQRT_E and w1[1] < 0.5 * w1[0]


@pytest.mark.parametrize("change,match", [
    (dict(cutoff=torch.tensor(5.0)), "cutoff must be a finite number > 0"),
    (dict(cutoff="23"), "cutoff must be a finite number > 0"),
    (dict(cutoff=-1.0), "cutoff must be a finite number > 0"),
    (dict(near=math.nan), "near must be a finite number"),
    (dict(max_kernels_per_pixel=4.0), r"max_kernels_per_pixel must be an int in 1\.\.32"),
    (dict(max_kernels_per_pixel=True), r"max_kernels_per_pixel must be an int in 1\.\.32"),
    (dict(means=torch.zeros(B, N, 3, dtype=torch.bfloat16)), "means must have dtype"),
    (dict(means=torch.zeros(1, B, N, 3)), r"means must have shape \(B, N, 3\)"),
    (dict(features=torch.zeros(N, 0)), "D >= 1"),
    (dict(features=torch.zeros(3, N, D)), r"features must have shape \(B, N, D\)"),
    (dict(features=[[1.0] * D] * N), "features must be a torch.Tensor"),
    (dict(intrinsics=torch.tensor([5.0, 5.0, 3.0, 3.0])), r"intrinsics must have shape \(B, 4\)"),
    (dict(intrinsics=torch.eye(3).repeat(B, 1, 1)), r"intrinsics must have shape \(B, 4\)"),
    (dict(intrinsics=torch.tensor([[5, 5, 3, 3]]).repeat(B, 1)), "intrinsics must have dtype"),
    (dict(precisions=torch.eye(3)), r"precisions must have shape \(B, N, 3, 3\)"),
])
def test_malformed_render_calls_name_the_argument(change, match):
    both_raise(match, **change)


@pytest.mark.parametrize("change,match", [
    (dict(tile_size=8.0), r"tile_size must be an int in 1\.\.64"),
    (dict(tile_size=0), r"tile_size must be an int in 1\.\.64"),
    (dict(binning="no"), "binning must be a bool"),  # used to mean True
])
def test_render_tuning_arguments_are_checked(change, match):
    with pytest.raises(ValueError, match=match):
        nbf_ext.render(**args(), **change)


def test_odd_but_meaningful_render_calls():
    want = nbf_ext.render(**args())
    # NumPy integers, non-contiguous and expanded inputs, float64 intrinsics: the same result.
    kw = args()
    same = [
        dict(max_kernels_per_pixel=np.int64(10)),
        dict(means=kw["means"].transpose(0, 1).contiguous().transpose(0, 1)),
        dict(precisions=(50 * torch.eye(3)).expand(B, N, 3, 3)),
        dict(intrinsics=kw["intrinsics"].double()),
        dict(tile_size=np.int32(4), binning=False),
    ]
    for change in same:
        got = nbf_ext.render(**args(**change))
        assert all(torch.equal(a, b) for a, b in zip(got, want)), change
    # No kernels, or no images: empty outputs of the documented shapes.
    out = nbf_ext.render(**args(means=torch.zeros(B, 0, 3), precisions=torch.zeros(B, 0, 3, 3),
                                features=torch.zeros(0, D)))
    assert out.features.shape == (B, H, W, D) and not out.features.any() and (out.indices == -1).all()
    out = nbf_ext.render(**args(means=torch.zeros(0, N, 3), precisions=torch.zeros(0, N, 3, 3),
                                intrinsics=torch.zeros(0, 4)))
    assert out.weights.shape == (0, H, W, 10)
    # More slots than kernels: the trailing ones stay empty. NaN kernels are never selected.
    out = nbf_ext.render(**args(), max_kernels_per_pixel=32)
    assert (out.indices[..., N:] == -1).all() and not out.weights[..., N:].any()
    nan_means = args()["means"].clone()
    nan_means[:, 2] = math.nan
    out = nbf_ext.render(**args(means=nan_means))
    assert out.indices.ne(2).all() and torch.isfinite(out.features).all()


def splat_args():
    out = nbf_ext.render(**args())
    return out.indices, out.weights, torch.randn(B, H, W, 4, generator=torch.Generator().manual_seed(1))


@pytest.mark.parametrize("num_kernels,match", [
    (2**40, "num_kernels must be an int in 0..1073741823"),  # used to die in the allocator (35 TB)
    (2**30, "num_kernels must be an int in 0..1073741823"),  # B * N past int32
    (5.0, "num_kernels must be an int"),
    (-1, "num_kernels must be an int"),
    (True, "num_kernels must be an int"),
])
def test_splat_num_kernels_is_checked(num_kernels, match):
    for fn in (nbf_ext.splat, nbf_ext.splat_reference):
        with pytest.raises(ValueError, match=match):
            fn(*splat_args(), num_kernels)


@pytest.mark.parametrize("k", [0, 33])
def test_splat_slot_count_is_checked_in_every_backend(k):
    idx = torch.full((B, H, W, k), -1, dtype=torch.int32)
    for fn in (nbf_ext.splat, nbf_ext.splat_reference):
        with pytest.raises(ValueError, match=r"indices must have shape \(B, H, W, K\) with K in 1\.\.32"):
            fn(idx, torch.zeros(B, H, W, k), torch.zeros(B, H, W, 4), N)


@pytest.mark.parametrize("make,match", [
    (lambda i, w, f: (i, w, f.permute(0, 3, 1, 2)), "image_features must have shape"),  # channel-first
    (lambda i, w, f: (i, w, f[:1]), "image_features must have shape"),
    (lambda i, w, f: (i, w, f.double()), "image_features must have the dtype of weights"),
    (lambda i, w, f: (i.float(), w, f), "indices must have dtype"),
    (lambda i, w, f: (i, i, f), "weights must have dtype"),
    (lambda i, w, f: (i, w[..., :3], f), "weights must have shape"),
    (lambda i, w, f: (i, w, f.to("meta")), "must be on one device"),
])
def test_malformed_splat_calls_name_the_argument(make, match):
    for fn in (nbf_ext.splat, nbf_ext.splat_reference):
        with pytest.raises(ValueError, match=match):
            fn(*make(*splat_args()), N)


def test_odd_but_meaningful_splat_calls():
    idx, w, f = splat_args()
    want = nbf_ext.splat(idx, w, f, N)
    ref = nbf_ext.splat_reference(idx, w, f, N)
    torch.testing.assert_close(want, ref, rtol=1e-6, atol=1e-6)  # float32 sums in another order
    # int64 indices, a NumPy N, non-contiguous inputs: the same sums.
    for got in (nbf_ext.splat(idx.long(), w, f, np.int64(N)),
                nbf_ext.splat(idx.transpose(1, 2).contiguous().transpose(1, 2), w.transpose(1, 2).contiguous().transpose(1, 2), f, N)):
        assert all(torch.equal(a, b) for a, b in zip(got, want))
    # Any negative index is an empty slot, like -1.
    neg = torch.where(idx < 0, torch.full_like(idx, -7), idx)
    assert all(torch.equal(a, b) for a, b in zip(nbf_ext.splat(neg, w, f, N), want))
    # N = 0 (all slots empty): empty sums.
    sums, wsum = nbf_ext.splat(torch.full_like(idx, -1), w, f, 0)
    assert sums.shape == (B, 0, 4) and wsum.shape == (B, 0)
    # An index >= N is refused on the CPU (the CUDA kernels skip it: they cannot raise).
    with pytest.raises(ValueError, match="num_kernels"):
        nbf_ext.splat(idx, w, f, 2)
