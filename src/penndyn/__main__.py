"""python -m penndyn: the command line."""

import sys

from penndyn.cli import main

sys.exit(main())
