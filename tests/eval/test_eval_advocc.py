"""The AdvOcc grid, batched patch pasting and the worst-position search."""

import torch

from nbf.data.occlusion import Patch, paste_patch
from nbf.eval import advocc_grid, paste_patches, visible_under_patches, worst_positions


def test_grids_have_the_papers_position_counts():
    pos40, s40 = advocc_grid("advocc40", 320)
    pos80, s80 = advocc_grid("advocc80", 320)
    assert pos40.shape == (400, 2) and pos80.shape == (256, 2)
    assert (s40, s80) == (57, 114)


def test_batched_paste_equals_the_numpy_paste_per_position():
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 255, (2, 3, 40, 40), generator=g).float()
    positions = torch.tensor([[0, 0], [30, 5], [-4, 35], [12, 12]])
    textures = torch.randint(0, 255, (4, 3, 9, 9), generator=g).float()
    out = paste_patches(images, positions, textures)
    assert out.shape == (2, 4, 3, 40, 40)
    for b in range(2):
        for p, (x, y) in enumerate(positions.tolist()):
            ref = paste_patch(images[b].permute(1, 2, 0).numpy(), Patch(x, y, 9),
                              textures[p].permute(1, 2, 0).numpy())
            assert torch.equal(out[b, p], torch.from_numpy(ref).permute(2, 0, 1))


def test_joints_under_the_patch_or_outside_the_crop_are_excluded():
    kp = torch.zeros(1, 14, 3)
    kp[..., 2] = 1.0
    kp[0, :, 0] = 50.0
    kp[0, :, 1] = 50.0
    kp[0, 0, :2] = torch.tensor([10.0, 10.0])  # under patch 0 (corner 5,5, side 10)
    kp[0, 1, :2] = torch.tensor([14.5, 10.0])  # just outside patch 0 (covers x < 14.5)
    kp[0, 2, :2] = torch.tensor([-0.6, 10.0])  # outside the crop
    kp[0, 3, 2] = 0.0  # labelled invisible
    vis = visible_under_patches(kp, torch.tensor([[5, 5], [80, 80]]), 10, 64, 64)
    assert vis.shape == (1, 2, 14)
    assert not vis[0, 0, 0] and vis[0, 1, 0]
    assert vis[0, 0, 1]
    assert not vis[0, :, 2].any() and not vis[0, :, 3].any()
    assert vis[0, :, 4:].all()


def test_worst_position_is_where_the_predictor_breaks():
    B, S = 2, 32
    images = torch.zeros(B, 1, S, S)
    images[:, 0, S - 1, S - 1] = 10.0 + torch.arange(B)  # image id, under no patch
    truth = torch.randn(B, 14, 3, generator=torch.Generator().manual_seed(1))
    kp = torch.zeros(B, 14, 3)
    kp[..., 0], kp[..., 1], kp[..., 2] = 2.0, 2.0, 1.0  # every joint at the top-left corner
    positions = torch.tensor([[0, 0], [16, 16], [20, 0], [0, 20]])
    textures = torch.ones(4, 1, 8, 8)
    bad = torch.tensor([[16, 16], [0, 20]])  # per image, the position that breaks it

    def predict(x):  # exact unless the pixel of that image's bad patch is covered
        img = (x[:, 0, S - 1, S - 1] - 10.0).long()
        hit = x[torch.arange(x.shape[0]), 0, bad[img, 1] + 1, bad[img, 0] + 1] > 0
        out = truth[img].clone()
        out[hit, 5, 0] += 0.5  # a 500 mm error on a visible joint (no hip: the root stays)
        return out

    res = worst_positions(predict, images, truth, kp, positions, textures, chunk=3)
    assert res.index.tolist() == [1, 3]
    # position 0 covers the joints: no visible joint there, never chosen
    assert torch.isinf(res.errors[:, 0]).all()
    assert torch.allclose(res.error, torch.full((B,), 500.0 / 14), rtol=1e-5)
