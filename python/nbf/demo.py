"""``nbf.demo``: the documented name of :mod:`nbf.inference.demo` (the same module)."""
import sys

from nbf.inference import demo

sys.modules[__name__] = demo
