"""``python -m nbf …`` (and ``torchrun -m nbf train …``): the ``nbf`` command line."""

import sys

from nbf.cli import main

sys.exit(main())
