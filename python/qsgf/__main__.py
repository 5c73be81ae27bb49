"""`python -m qsgf ...`: the same commands as `qsgf ...`."""

import sys

from qsgf.cli import main

sys.exit(main())
