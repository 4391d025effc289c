"""``nbf.infer_people``: the documented name of :mod:`nbf.inference.people` (the same module)."""
import sys

from nbf.inference import people

sys.modules[__name__] = people
