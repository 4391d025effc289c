"""Body models in SMPL's layout.

Layering: ``rotations`` and ``lbs`` are stateless maths on tensors; ``io`` reads .pkl/.npz files
into numpy (no chumpy needed); ``model.BodyModel`` holds a model's arrays in buffers and returns
a frozen ``BodyOutput``; ``template`` loads the shipped Anny-derived model; ``build_template``
is the developers' command that makes it (the only module that needs ``anny``); ``export``
writes meshes with trimesh.
"""

from . import constants
from .model import BodyModel, BodyOutput
from .template import TEMPLATE_PATH, load_template

__all__ = ["BodyModel", "BodyOutput", "load_template", "TEMPLATE_PATH", "constants"]
