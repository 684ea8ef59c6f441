"""`python -m rlbr ...`: the same as the `rlbr` command."""

import sys

from rlbr.cli import main

sys.exit(main())
