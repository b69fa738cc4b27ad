"""``python -m recorder``: the recorder process (see recorder/process.py)."""

import sys

from recorder.process import main

sys.exit(main())
