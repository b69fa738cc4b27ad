"""``python -m world``: the world process (see world/process.py)."""

import sys

from world.process import main

sys.exit(main())
