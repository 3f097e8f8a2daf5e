"""`python -m sfm tracks.npz -o OUT` (see sfm.cli)."""

import sys

from sfm.cli import main

sys.exit(main())
