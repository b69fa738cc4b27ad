"""The recorder: Rerun recordings of runs (``rrd``), the recorder process, reading them back.

Rerun reads its environment once, when it is imported, so it is set here, before any module
of this package imports it:

- ``CI``: Rerun's viewer sends anonymous usage data unless it is set (re_analytics); the
  project's tools and tests never want that.
- ``RUST_LOG``, only while Rerun is imported, and only when the user has not set it: Rerun's
  default level (warn), less the warning that a file has no footer, which the recording of a
  long run leaves out on purpose (``recorder.rrd.FOOTER_MAX_STEPS``).  Removed afterwards, so
  the processes this one starts (a router reads RUST_LOG too) do not inherit it.
"""

import os

os.environ.setdefault("CI", "1")
_RUST_LOG_GIVEN = "RUST_LOG" in os.environ
if not _RUST_LOG_GIVEN:
    os.environ["RUST_LOG"] = "warn,re_log_encoding::rrd::file_sink=error"
try:
    import rerun  # noqa: F401
finally:
    if not _RUST_LOG_GIVEN:
        del os.environ["RUST_LOG"]
