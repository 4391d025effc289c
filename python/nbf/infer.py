"""``nbf.infer``: the documented name of :mod:`nbf.inference.images` (the same module)."""
import sys

from nbf.inference import images

sys.modules[__name__] = images
