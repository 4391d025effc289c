"""Neural Body Volume: Gaussian kernels on a body model, posed by LBS, with limbs and
pose-dependent orientation weights (docs/method.md sections 2 and 3).

Layering: ``limbs`` and ``orientation`` are stateless maths on joints and directions;
``kernels`` builds a volume from a mesh in numpy (placement, adjacency, precisions);
``volume.NeuralBodyVolume`` holds the result in buffers, poses it in torch and renders it
with its own ``RenderSettings``; ``labels`` turns a mesh z-buffer's surface map into
feature-map training labels; ``quality`` measures how well the volume fits the mesh;
``export`` writes glyph meshes and renders previews through ``nbf_ext.render``. Depends on ``nbf.body``
and on ``nbf_ext``'s public functions only.
"""

from .limbs import LIMB_NAMES, NUM_LIMBS, limb_directions
from .orientation import OrientationConfig
from .labels import FeatureLabels, feature_labels
from .volume import NBVOutput, NeuralBodyVolume, RenderSettings, posed_precisions

__all__ = ["NeuralBodyVolume", "NBVOutput", "OrientationConfig", "LIMB_NAMES", "NUM_LIMBS",
           "limb_directions", "posed_precisions", "RenderSettings", "FeatureLabels",
           "feature_labels"]
