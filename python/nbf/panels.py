"""``nbf.panels``: the documented name of :mod:`nbf.inference.panels` (the same module)."""
import sys

from nbf.inference import panels

sys.modules[__name__] = panels
