"""The synthetic engine's z-buffer rasterizer on toy meshes."""

import numpy as np
import pytest
import torch

from nbf.data.raster import front_facing, project, rasterize


def _tri(x0, y0, x1, y1, x2, y2, z):
    return [[x0, y0, z], [x1, y1, z], [x2, y2, z]]


def test_near_triangle_hides_far_one_in_either_order():
    near = _tri(10, 10, 50, 10, 10, 50, 2.0)
    far = _tri(0, 0, 60, 0, 0, 60, 5.0)
    for order in ((near, far), (far, near)):
        v = torch.tensor(order[0] + order[1], dtype=torch.float32)
        f = torch.tensor([[0, 1, 2], [3, 4, 5]])
        frag = rasterize(v, f, 64, 64)
        near_id = 0 if order[0] is near else 1
        assert frag.face[20, 20] == near_id  # inside both: the near one wins
        assert frag.depth[20, 20] == pytest.approx(2.0)
        assert frag.face[5, 5] == 1 - near_id  # only the far one covers this pixel
        assert frag.depth[5, 5] == pytest.approx(5.0)
        assert frag.face[63, 63] == -1 and torch.isinf(frag.depth[63, 63])


def test_interpenetrating_triangles_split_by_depth():
    # A tilted triangle crosses a flat one at x = 30: left of it the tilted one is nearer.
    v = torch.tensor([[0, 0, 3.0], [60, 0, 3.0], [0, 60, 3.0],
                      [0, 0, 2.0], [60, 0, 4.0], [0, 60, 2.0]])
    frag = rasterize(v, torch.tensor([[0, 1, 2], [3, 4, 5]]), 64, 64)
    assert frag.face[5, 10] == 1 and frag.face[5, 45] == 0


def test_square_covers_exact_pixel_centres_and_barycentrics_interpolate():
    # Two triangles spanning x, y in [1.5, 9.5]: pixel centres 2..9 → 8 x 8 = 64 pixels.
    v = torch.tensor([[1.5, 1.5, 1.0], [9.5, 1.5, 1.0], [9.5, 9.5, 1.0], [1.5, 9.5, 1.0]])
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    frag = rasterize(v, f, 12, 12)
    assert int(frag.mask.sum()) == 64
    assert frag.mask[2:10, 2:10].all()
    # the interpolated x coordinate reproduces the pixel centre (float32 sums: 1e-4 px)
    fid = frag.face[frag.mask]
    xs = (v[f[fid]][..., 0] * frag.bary[frag.mask]).sum(-1)
    cols = torch.nonzero(frag.mask)[:, 1].float()
    assert torch.allclose(xs, cols, atol=1e-4)


def test_perspective_correct_depth_on_a_slanted_plane():
    K = torch.tensor([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])
    # plane z = 2 + 0.5 x in camera space, covered by one big triangle
    pts = torch.tensor([[-1.0, -1.0, 1.5], [1.0, -1.0, 2.5], [-1.0, 1.0, 1.5]])
    frag = rasterize(project(pts, K), torch.tensor([[0, 1, 2]]), 64, 64)
    ys, xs = torch.nonzero(frag.mask, as_tuple=True)
    # back-project each pixel's ray and intersect the plane analytically
    u = (xs.float() - 32) / 100
    z_true = 2.0 / (1.0 - 0.5 * u)
    # float32 inverse-depth interpolation: relative error ~1e-6, allow 1e-4
    assert torch.allclose(frag.depth[ys, xs], z_true, rtol=1e-4)


def test_back_faces_are_culled_and_empty_input_is_fine():
    v = torch.tensor([[-1.0, -1.0, 5.0], [1.0, -1.0, 5.0], [-1.0, 1.0, 5.0]])
    f = torch.tensor([[0, 1, 2]])
    # this winding's normal (0,0,4) points away from the camera at the origin
    assert not bool(front_facing(v, f)[0])
    assert bool(front_facing(v, f.flip(1))[0])
    K = torch.tensor([[10.0, 0, 8], [0, 10.0, 8], [0, 0, 1]])
    frag = rasterize(project(v, K), f, 16, 16, face_mask=front_facing(v, f))
    assert not frag.mask.any()
    behind = v.clone()
    behind[:, 2] = -5.0
    assert not rasterize(behind, f, 16, 16).mask.any()
    assert rasterize(torch.zeros(0, 3), torch.zeros(0, 3, dtype=torch.int64), 4, 4).face.eq(-1).all()


def test_random_triangle_soup_matches_brute_force():
    rng = np.random.default_rng(0)
    n = 30
    xy = rng.uniform(-5, 37, size=(n, 3, 2))
    z = rng.uniform(1, 10, size=(n, 1, 1)) + rng.uniform(0, 0.5, size=(n, 3, 1))
    v = torch.tensor(np.concatenate([xy, z], -1).reshape(-1, 3), dtype=torch.float32)
    f = torch.arange(3 * n).reshape(n, 3)
    frag = rasterize(v, f, 32, 32)
    # brute force in float64: every pixel, every triangle
    yy, xx = np.mgrid[0:32, 0:32]
    best = np.full((32, 32), np.inf)
    for t in range(n):
        (ax, ay), (bx, by), (cx, cy) = xy[t]
        d = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
        l1 = ((xx - ax) * (cy - ay) - (cx - ax) * (yy - ay)) / d
        l2 = ((bx - ax) * (yy - ay) - (xx - ax) * (by - ay)) / d
        l0 = 1 - l1 - l2
        inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
        zt = z[t, :, 0]
        depth = 1.0 / (l0 / zt[0] + l1 / zt[1] + l2 / zt[2])
        best = np.where(inside & (depth < best), depth, best)
    got = frag.depth.numpy()
    covered = np.isfinite(best)
    # coverage may differ only on pixel centres lying on an edge (float32 vs float64)
    assert (covered != np.isfinite(got)).sum() <= 3
    both = covered & np.isfinite(got)
    assert np.allclose(got[both], best[both], rtol=1e-4)  # float32 depth: ~1e-6 relative
