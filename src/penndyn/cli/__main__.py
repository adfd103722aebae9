import sys

from penndyn.cli import main

sys.exit(main())
