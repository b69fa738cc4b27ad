"""``python -m protocol.security init|certs ...``: see :mod:`protocol.security.cli`."""

from __future__ import annotations

import sys

from protocol.security.cli import main

if __name__ == "__main__":
    sys.exit(main())
