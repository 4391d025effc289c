"""Reading body model files in SMPL's layout (.pkl or .npz) into plain numpy arrays.

SMPL's official .pkl files are Python-2 pickles (hence latin-1) whose ``v_template``,
``shapedirs`` and ``posedirs`` are ``chumpy`` arrays and whose ``J_regressor`` is a scipy sparse
matrix. chumpy is unmaintained and does not import on current numpy, so the unpickler below maps
every ``chumpy.*`` class to a stand-in that only keeps the array. scipy is imported only by the
pickle itself when it holds a sparse matrix.
"""

from __future__ import annotations

import os
import pickle
from typing import Any

import numpy as np

# keys of the SMPL layout this package reads; anything else in a file is kept as-is
REQUIRED_KEYS = ("v_template", "f", "weights", "shapedirs", "J_regressor", "kintree_table")
OPTIONAL_KEYS = ("posedirs", "J_regressor_h36m")


class ChumpyStandIn:
    """Takes the place of any chumpy class while unpickling; exposes the stored array.

    A pickled leaf ``chumpy.Ch`` carries its value under ``x`` in its instance dict.
    """

    def __init__(self, *args, **kwargs):
        self._state: dict[str, Any] = {}
        self._args = args

    def __setstate__(self, state):
        # chumpy pickles either a plain dict or a (dict, slots) pair
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[0], dict):
            state = state[0]
        self._state = dict(state) if isinstance(state, dict) else {"x": state}

    def __array__(self, dtype=None, copy=None):
        if "x" not in self._state:
            raise ValueError(
                "this pickle holds a chumpy expression, not a stored array; convert the file "
                "to .npz with chumpy installed (keys of the object: "
                f"{sorted(self._state)})")
        arr = np.asarray(self._state["x"])
        return arr.astype(dtype) if dtype is not None else arr


class _SMPLUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if module == "chumpy" or module.startswith("chumpy."):
            return ChumpyStandIn
        return super().find_class(module, name)


def _to_numpy(value: Any) -> Any:
    """Densify sparse matrices and chumpy stand-ins; leave other values alone."""
    if hasattr(value, "toarray") and hasattr(value, "nnz"):  # scipy sparse
        return np.asarray(value.toarray())
    if isinstance(value, ChumpyStandIn):
        return np.asarray(value)
    return value


def load_pickle(path: str | os.PathLike) -> dict[str, Any]:
    """Read an SMPL-layout pickle without chumpy."""
    with open(path, "rb") as fh:
        data = _SMPLUnpickler(fh, encoding="latin1").load()
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a dict of arrays, got {type(data).__name__}")
    return {k: _to_numpy(v) for k, v in data.items()}


def load_npz(path: str | os.PathLike) -> dict[str, Any]:
    """Read an SMPL-layout .npz (no pickled objects allowed)."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def load_model_dict(path: str | os.PathLike) -> dict[str, Any]:
    """Read a .pkl or .npz body model file and check the SMPL layout.

    Returns a dict with at least REQUIRED_KEYS as numpy arrays: v_template [V, 3], f [F, 3],
    weights [V, J], shapedirs [V, 3, L], J_regressor [J, V], kintree_table [2, J].
    """
    ext = os.path.splitext(str(path))[1].lower()
    if ext == ".pkl":
        data = load_pickle(path)
    elif ext == ".npz":
        data = load_npz(path)
    else:
        raise ValueError(f"{path}: unsupported body model file type {ext!r} (use .pkl or .npz)")
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise ValueError(f"{path}: not an SMPL-layout model, missing keys {missing}")
    check_layout(data, str(path))
    return data


def check_layout(data: dict[str, Any], where: str = "model") -> None:
    """Raise ValueError naming the key whose shape does not fit the SMPL layout."""
    V = np.shape(data["v_template"])[0]
    J = np.shape(data["kintree_table"])[-1]
    expect = {
        "v_template": (V, 3), "weights": (V, J), "J_regressor": (J, V), "kintree_table": (2, J),
    }
    for key, shape in expect.items():
        if tuple(np.shape(data[key])) != shape:
            raise ValueError(f"{where}: {key} has shape {np.shape(data[key])}, expected {shape}")
    sd = np.shape(data["shapedirs"])
    if len(sd) != 3 or sd[:2] != (V, 3):
        raise ValueError(f"{where}: shapedirs has shape {sd}, expected ({V}, 3, L)")
    f = np.shape(data["f"])
    if len(f) != 2 or f[1] != 3:
        raise ValueError(f"{where}: f has shape {f}, expected (F, 3)")
    if "posedirs" in data and data["posedirs"] is not None:
        pd = np.shape(data["posedirs"])
        if len(pd) != 3 or pd[:2] != (V, 3) or pd[2] != (J - 1) * 9:
            raise ValueError(f"{where}: posedirs has shape {pd}, expected ({V}, 3, {(J - 1) * 9})")
