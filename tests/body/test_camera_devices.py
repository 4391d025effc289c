"""nbf.camera on the device × dtype grid of tests/conftest.py: every function returns its
result in the dtype and on the device of its inputs, with the values of the CPU's float64."""

import torch

from nbf.camera import (crop_intrinsics, feature_map_intrinsics, flip_180, mirror_pose,
                        translation_to_weak_perspective, weak_perspective_to_translation)

# float32: the round trip s -> t_z = 2f/(S s) -> s divides twice, a few ulp of s (~1e-7 each)
RTOL = {torch.float32: 1e-6, torch.float64: 1e-12}


def _rotations(n, dtype, device, seed):
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(n, 3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.linalg.det(q))[:, None, None]  # det +1
    return q.to(dtype=dtype, device=device)


def test_weak_perspective_round_trip(device, dtype):
    cam = torch.tensor([[0.9, 0.05, -0.1], [1.3, -0.2, 0.3]], dtype=dtype, device=device)
    t = weak_perspective_to_translation(cam)
    assert t.dtype == dtype and t.device.type == device.type
    want_z = 2 * 5000.0 / 320 / torch.tensor([0.9, 1.3], dtype=torch.float64)
    torch.testing.assert_close(t[:, 2].cpu().double(), want_z, rtol=RTOL[dtype], atol=0)
    back = translation_to_weak_perspective(t)
    assert back.dtype == dtype and back.device.type == device.type
    torch.testing.assert_close(back, cam, rtol=RTOL[dtype], atol=0)


def test_crop_and_feature_map_intrinsics(device, dtype):
    k = crop_intrinsics(3, dtype=dtype, device=device)
    assert k.dtype == dtype and k.device.type == device.type
    # 5000, 159.5 and the stride-4 values 1250, 39.5 are exact in both dtypes
    assert k.cpu().tolist() == [[5000.0, 5000.0, 159.5, 159.5]] * 3
    kf = feature_map_intrinsics(k)
    assert kf.dtype == dtype and kf.device.type == device.type
    assert kf.cpu().tolist() == [[1250.0, 1250.0, 39.5, 39.5]] * 3


def test_flip_twice_is_the_identity(device, dtype):
    orient = _rotations(2, dtype, device, seed=1)
    pose = _rotations(46, dtype, device, seed=2).reshape(2, 23, 3, 3)
    transl = torch.tensor([[0.1, -0.2, 5.0], [0.0, 0.3, 8.0]], dtype=dtype, device=device)
    root = transl + torch.tensor([0.0, -0.25, 0.02], dtype=dtype, device=device)
    once = flip_180(orient, pose, transl, root)
    for got, like in zip(once, (orient, pose, transl)):
        assert got.dtype == dtype and got.device.type == device.type and got.shape == like.shape
    assert not torch.equal(once[0], orient)  # the turn does something
    # sign flips and a permutation only (and root − transl twice): bit for bit back
    twice = flip_180(*once, root)
    assert torch.equal(twice[0], orient) and torch.equal(twice[1], pose)
    torch.testing.assert_close(twice[2], transl, rtol=RTOL[dtype], atol=0)
    assert torch.equal(mirror_pose(mirror_pose(pose)), pose)

