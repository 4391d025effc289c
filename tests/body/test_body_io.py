"""Loading SMPL-layout model files: .npz and chumpy-era .pkl without chumpy."""

import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse
import torch

from nbf.body import BodyModel
from nbf.body.io import ChumpyStandIn, load_model_dict

V, J, L = 30, 24, 4


def _toy_model(seed=0):
    """A small SMPL-layout dict: V vertices on a line of joints, random weights and shapes."""
    rng = np.random.default_rng(seed)
    parents = np.array([-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18,
                        19, 20, 21])
    kintree = np.stack([parents, np.arange(J)]).astype(np.int64)
    kintree[0, 0] = 2**32 - 1  # what SMPL's files store for the root's parent
    weights = rng.random((V, J))
    weights /= weights.sum(1, keepdims=True)
    J_reg = rng.random((J, V)) * (rng.random((J, V)) < 0.3)
    J_reg[:, 0] += 1e-3
    J_reg /= J_reg.sum(1, keepdims=True)
    return {
        "v_template": rng.normal(size=(V, 3)), "f": rng.integers(0, V, size=(20, 3)),
        "weights": weights, "shapedirs": 0.01 * rng.normal(size=(V, 3, L)),
        "posedirs": 0.001 * rng.normal(size=(V, 3, (J - 1) * 9)),
        "J_regressor": J_reg, "kintree_table": kintree,
    }


@pytest.fixture
def fake_chumpy(monkeypatch):
    """A module at chumpy.ch with a class Ch, enough to pickle objects shaped like chumpy's."""
    pkg = types.ModuleType("chumpy")
    mod = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = np.asarray(x)  # chumpy keeps a leaf's value in its instance dict as 'x'
            self._dirty_vars = set()

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    mod.Ch = Ch
    pkg.ch = mod
    monkeypatch.setitem(sys.modules, "chumpy", pkg)
    monkeypatch.setitem(sys.modules, "chumpy.ch", mod)
    return Ch


def test_chumpy_pickle_loads_without_chumpy(tmp_path, fake_chumpy, monkeypatch):
    data = _toy_model()
    stored = dict(data)
    for key in ("v_template", "shapedirs", "posedirs"):
        stored[key] = fake_chumpy(data[key])
    stored["J_regressor"] = scipy.sparse.csc_matrix(data["J_regressor"])
    stored["bs_style"] = "lbs"
    path = tmp_path / "model.pkl"
    with open(path, "wb") as fh:
        pickle.dump(stored, fh, protocol=2)
    # loading must not need chumpy: remove the fake before reading
    monkeypatch.delitem(sys.modules, "chumpy")
    monkeypatch.delitem(sys.modules, "chumpy.ch")
    with pytest.raises(ModuleNotFoundError):
        pickle.load(open(path, "rb"))  # a plain unpickler really needs chumpy
    loaded = load_model_dict(path)
    for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "f"):
        assert isinstance(loaded[key], np.ndarray), key
        np.testing.assert_array_equal(loaded[key], data[key], err_msg=key)
    assert loaded["bs_style"] == "lbs"


def test_latin1_python2_style_pickle(tmp_path):
    """Python-2 pickles of numpy arrays need encoding='latin1'; protocol 2 bytes mimic them."""
    data = _toy_model(1)
    path = tmp_path / "py2.pkl"
    with open(path, "wb") as fh:
        pickle.dump(data, fh, protocol=2)
    loaded = load_model_dict(path)
    np.testing.assert_array_equal(loaded["v_template"], data["v_template"])


def test_npz_and_pkl_give_the_same_model(tmp_path):
    data = _toy_model(2)
    np.savez(tmp_path / "m.npz", **data)
    with open(tmp_path / "m.pkl", "wb") as fh:
        pickle.dump(data, fh)
    a, b = BodyModel.from_file(tmp_path / "m.npz"), BodyModel.from_file(tmp_path / "m.pkl")
    assert a.parents[0] == -1 and a.parents[4] == 1
    g = torch.Generator().manual_seed(0)
    pose = 0.3 * torch.randn(2, 69, generator=g)
    betas = torch.randn(2, L, generator=g)
    oa, ob = a(betas=betas, body_pose=pose), b(betas=betas, body_pose=pose)
    assert torch.equal(oa.vertices, ob.vertices) and torch.equal(oa.joints, ob.joints)
    assert oa.joints_h36m is None  # no evaluation regressor in this file


def test_h36m_regressor_file(tmp_path):
    data = _toy_model(3)
    np.savez(tmp_path / "m.npz", **data)
    reg = np.zeros((17, V))
    reg[np.arange(17), np.arange(17)] = 1.0  # joint i = vertex i
    np.save(tmp_path / "h36m.npy", reg)
    bm = BodyModel.from_file(tmp_path / "m.npz", h36m_regressor=tmp_path / "h36m.npy")
    out = bm(body_pose=0.2 * torch.ones(1, 69))
    assert torch.allclose(out.joints_h36m[0], out.vertices[0, :17])
    # LSP-14 = H36M-17 at (3, 2, 1, 4, 5, 6, 16, 15, 14, 11, 12, 13, 8, 10)
    assert torch.equal(out.joints_lsp[0, 0], out.joints_h36m[0, 3])
    assert torch.equal(out.joints_lsp[0, 13], out.joints_h36m[0, 10])


def test_bad_files_name_the_key(tmp_path):
    data = _toy_model()
    bad = dict(data, weights=data["weights"][:, :10])
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(ValueError, match="weights"):
        load_model_dict(tmp_path / "bad.npz")
    missing = {k: v for k, v in data.items() if k != "J_regressor"}
    np.savez(tmp_path / "missing.npz", **missing)
    with pytest.raises(ValueError, match="J_regressor"):
        load_model_dict(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="unsupported"):
        load_model_dict(tmp_path / "model.obj")


def test_chumpy_expression_without_value_is_refused():
    obj = ChumpyStandIn()
    obj.__setstate__({"a": 1, "b": 2})
    with pytest.raises(ValueError, match="chumpy expression"):
        np.asarray(obj)
