"""A Zenoh router in this process: ``python -m protocol.router [--listen tcp/HOST:PORT]``.

Every other process of a run is a client of it.  It runs until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import sys

from protocol.transport import (
    DEFAULT_ENDPOINT,
    Stopper,
    add_transport_args,
    make_config,
    open_session,
    setup_logging,
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m protocol.router", description=__doc__)
    add_transport_args(parser, router=True)
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="another router to connect to (optional)",
    )
    args = parser.parse_args(argv)
    log = setup_logging("router")
    stop = Stopper().install()
    listen = args.listen or [DEFAULT_ENDPOINT]
    conf = make_config("router", connect=args.connect, listen=listen, config_file=args.zenoh_config)
    session = open_session(conf, "router")
    try:
        log.info("listening on %s (zid %s)", ", ".join(listen), session.info.zid())
        print("router ready", flush=True)
        while not stop.wait(1.0):
            pass
    finally:
        session.close()
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
