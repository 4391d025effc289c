"""The compiled z-buffer op nbf_ext.rasterize_mesh: the same bits as the PyTorch rasterizer of the
CPU engine (nbf.data.raster.rasterize_batch, an independent implementation: two amax passes over
candidates, where the op max-reduces 64-bit keys), on random meshes with ties, off-screen,
behind-camera and degenerate faces; the CUDA kernel the same bits as the CPU twin. Bitwise, not
to a tolerance: both evaluate the same float32 operations in the same order, so any difference
is a bug (a contracted FMA, a different sum order, a wrong winner)."""

import pytest
import torch

import nbf_ext
from nbf.data.raster import rasterize_batch

pytestmark = pytest.mark.skipif(not nbf_ext.has_extension(), reason="compiled extension not built")
CUDA = torch.cuda.is_available() and nbf_ext.has_cuda_kernels()


def random_scene(seed, b=3, f=150, h=37, w=45):
    """Triangles of 1 to 15 px with centres spread past every image edge, depths from behind the
    camera to far away, shared vertices, degenerate faces (a repeated vertex), duplicated faces
    (exact depth ties) and a mask."""
    g = torch.Generator().manual_seed(seed)
    centre = torch.rand(b, f, 1, 2, generator=g) * torch.tensor([w * 1.4, h * 1.4]) - torch.tensor([w * 0.2, h * 0.2])
    size = 1.0 + 14.0 * torch.rand(b, f, 1, 1, generator=g)
    xy = centre + size * (torch.rand(b, f, 3, 2, generator=g) - 0.5)
    z = torch.rand(b, f, 1, 1, generator=g) * 6.0 - 0.5 + 0.3 * torch.rand(b, f, 3, 1, generator=g)
    verts = torch.cat([xy, z], -1).reshape(b, 3 * f, 3)  # about 1 in 12 faces behind the camera
    faces = torch.arange(3 * f).reshape(f, 3)
    faces[30:60, 0] = faces[60:90, 1]  # shared vertices
    faces[:10, 2] = faces[:10, 1]  # degenerate
    faces[10:20] = faces[20:30]  # duplicates: equal depth everywhere
    verts[:, :5, 0] = -1e4  # far off-screen left
    mask = torch.rand(b, f, generator=g) > 0.25
    return verts, faces, h, w, mask


def grid_mesh(b=4, n=16, h=64, w=64, seed=0):
    """A bumpy height field of 2 n^2 triangles seen from the front: every interior pixel lies
    on or next to an edge shared by two faces at equal depth."""
    g = torch.Generator().manual_seed(seed)
    u = torch.linspace(-4.0, w + 4.0, n + 1)
    vv = torch.linspace(-4.0, h + 4.0, n + 1)
    yy, xx = torch.meshgrid(vv, u, indexing="ij")
    z = 3.0 + 0.5 * torch.rand(b, n + 1, n + 1, generator=g)
    verts = torch.stack([xx.expand(b, -1, -1), yy.expand(b, -1, -1), z], -1).reshape(b, -1, 3)
    i = torch.arange(n)
    a = (i[:, None] * (n + 1) + i[None, :]).reshape(-1)
    faces = torch.cat([torch.stack([a, a + 1, a + n + 2], 1), torch.stack([a, a + n + 2, a + n + 1], 1)])
    return verts, faces, h, w


def assert_bitwise(got, want):
    for g, r, name in zip(got, want, ("face", "bary", "depth")):
        assert g.dtype == r.dtype and g.shape == r.shape, name
        same = (g == r) | (g.isnan() & r.isnan()) if g.is_floating_point() else g == r
        assert bool(same.all()), f"{name}: {int((~same).sum())} of {same.numel()} differ"


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("masked", [False, True])
def test_op_matches_the_pytorch_rasterizer(seed, masked):
    verts, faces, h, w, mask = random_scene(seed)
    mask = mask if masked else None
    got = nbf_ext.rasterize_mesh(verts, faces, h, w, mask)
    want = rasterize_batch(verts, faces, h, w, mask)
    assert_bitwise(got, want)
    assert 0.2 < float((got[0] >= 0).float().mean()) < 1.0  # the scene draws something, not all
    assert_bitwise(nbf_ext.rasterize_mesh_reference(verts, faces, h, w, mask), want)


def test_shared_edges_and_exact_ties():
    verts, faces, h, w = grid_mesh()
    got = nbf_ext.rasterize_mesh(verts, faces, h, w)
    assert_bitwise(got, rasterize_batch(verts, faces, h, w))
    assert bool((got[0] >= 0).all())  # a closed surface: no cracks along shared edges
    # The same faces twice: every pixel ties, and the copy with the higher index wins.
    f2 = len(faces)
    got2 = nbf_ext.rasterize_mesh(verts, torch.cat([faces, faces]), h, w)
    assert torch.equal(got2[0], got[0] + f2)
    assert torch.equal(got2[1], got[1]) and torch.equal(got2[2], got[2])


def test_one_triangle_known_answer():
    # A right triangle at depth 2 covering the pixel centres x + y <= 10 (66 pixels), its edges
    # clear of every centre (on an edge, float32 rounding decides).
    verts = torch.tensor([[[-0.5, -0.5, 2.0], [10.7, -0.5, 2.0], [-0.5, 10.7, 2.0]]])
    face, bary, depth = nbf_ext.rasterize_mesh(verts, torch.tensor([[0, 1, 2]]), 16, 16)
    yy, xx = torch.meshgrid(torch.arange(16), torch.arange(16), indexing="ij")
    inside = xx + yy <= 10
    assert torch.equal(face[0] >= 0, inside)
    assert bool((depth[0][inside] == 2.0).all()) and bool(depth[0][~inside].isinf().all())
    # Barycentrics of (x, y): ((x + 0.5) / 11.2, (y + 0.5) / 11.2) for vertices 1 and 2; the
    # float32 table and divisions leave a few ulps of 1.
    l1, l2 = (xx + 0.5) / 11.2, (yy + 0.5) / 11.2
    want = torch.stack([1 - l1 - l2, l1, l2], -1)[inside]
    torch.testing.assert_close(bary[0][inside], want.float(), atol=1e-6, rtol=0)
    assert bool((bary[0][~inside] == 0).all())


def test_near_plane_and_no_faces():
    verts = torch.tensor([[[0.0, 0.0, 2.0], [10.0, 0.0, 1e-6], [0.0, 10.0, 2.0]]])
    face, _, depth = nbf_ext.rasterize_mesh(verts, torch.tensor([[0, 1, 2]]), 8, 8)
    assert bool((face == -1).all()) and bool(depth.isinf().all())  # a vertex at depth 1e-6: not drawn
    face, bary, _ = nbf_ext.rasterize_mesh(verts, torch.zeros(0, 3, dtype=torch.int64), 8, 8)
    assert bool((face == -1).all()) and bool((bary == 0).all())


def test_threads_do_not_change_the_result():
    verts, faces, h, w, mask = random_scene(7, b=5)
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = nbf_ext.rasterize_mesh(verts, faces, h, w, mask)
        torch.set_num_threads(max(2, n))
        many = nbf_ext.rasterize_mesh(verts, faces, h, w, mask)
    finally:
        torch.set_num_threads(n)
    assert_bitwise(many, one)


def test_the_reference_runs_without_the_compiled_op(monkeypatch):
    import nbf_ext.raster as raster

    verts, faces, h, w, mask = random_scene(8)
    monkeypatch.setattr(raster, "use_extension", lambda device: False)
    assert_bitwise(nbf_ext.rasterize_mesh(verts, faces, h, w, mask), rasterize_batch(verts, faces, h, w, mask))


@pytest.mark.parametrize("fn", [nbf_ext.rasterize_mesh, nbf_ext.rasterize_mesh_reference])
def test_bad_input_names_the_argument(fn):
    verts, faces, h, w, mask = random_scene(0)
    bad = [
        ("verts_px", (verts[0], faces, h, w, None)),
        ("verts_px", (verts.long(), faces, h, w, None)),
        ("faces", (verts, faces.float(), h, w, None)),
        ("faces", (verts, faces[:, :2], h, w, None)),
        ("faces", (verts, faces + verts.shape[1], h, w, None)),
        ("faces", (verts, faces - 100, h, w, None)),
        ("height", (verts, faces, 0, w, None)),
        ("width", (verts, faces, h, 2.5, None)),
        ("face_mask", (verts, faces, h, w, mask[:, :-1])),
        ("face_mask", (verts, faces, h, w, mask.float())),
    ]
    for name, args in bad:
        with pytest.raises(ValueError, match=f"^{name} "):
            fn(*args)


def test_direct_op_calls_are_guarded():
    verts, faces, h, w, _ = random_scene(0)
    with pytest.raises(ValueError, match="verts_px"):
        torch.ops.nbf.rasterize_mesh(verts.double(), faces, h, w, None)
    with pytest.raises(ValueError, match="face_mask"):
        torch.ops.nbf.rasterize_mesh(verts, faces, h, w, torch.ones(1, 2, dtype=torch.bool))
    # Out-of-range vertex indices are skipped, not read.
    face, _, _ = torch.ops.nbf.rasterize_mesh(verts, torch.tensor([[0, 1, 10**6]]), h, w, None)
    assert bool((face == -1).all())


def test_fake_kernel_and_opcheck():
    verts, faces, h, w, mask = random_scene(1, b=2, f=100)
    torch.library.opcheck(torch.ops.nbf.rasterize_mesh.default, (verts, faces, h, w, mask),
                          test_utils=("test_schema", "test_faketensor"))


@pytest.mark.skipif(not CUDA, reason="needs CUDA kernels and a GPU")
@pytest.mark.parametrize("seed", range(4))
def test_cuda_matches_the_cpu_twin(seed):
    for verts, faces, h, w, mask in (random_scene(seed, b=6), (*grid_mesh(b=8, n=40, h=96, w=80, seed=seed), None)):
        want = nbf_ext.rasterize_mesh(verts, faces, h, w, mask)
        got = nbf_ext.rasterize_mesh(verts.cuda(), faces.cuda(), h, w, None if mask is None else mask.cuda())
        assert all(t.is_cuda for t in got)
        assert_bitwise(tuple(t.cpu() for t in got), want)
        # The PyTorch rasterizer on the GPU, the engine's other path, draws the same pixels.
        ref = rasterize_batch(verts.cuda(), faces.cuda(), h, w, None if mask is None else mask.cuda())
        assert float((ref[0].cpu() == want[0]).float().mean()) > 0.999
