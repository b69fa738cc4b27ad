"""``python -m agent``: one agent process (see agent/process.py)."""

import sys

from agent.process import main

sys.exit(main())
