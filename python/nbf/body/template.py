"""The shipped template: an SMPL-layout body model derived from Anny (not SMPL).

See ``assets/PROVENANCE.md`` for where it comes from and ``build_template.py`` for how it is made.
"""

from __future__ import annotations

import os

from .model import BodyModel

TEMPLATE_PATH = os.path.join(os.path.dirname(__file__), "assets", "nbf_template.npz")


def load_template(num_betas: int = 10) -> BodyModel:
    """The shipped Anny-derived body model (about 4,900 vertices, 16 shape components, T-pose
    rest, SMPL axes: y up, facing +z, metres)."""
    if not os.path.exists(TEMPLATE_PATH):
        raise FileNotFoundError(
            f"{TEMPLATE_PATH} is missing; rebuild it with `python -m nbf.body.build_template`")
    return BodyModel.from_file(TEMPLATE_PATH, num_betas=num_betas)
