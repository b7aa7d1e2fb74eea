"""`python -m distancenet ...` (also what `torchrun -m distancenet train ...` runs on every rank)."""

import sys

from .cli import main

sys.exit(main())
