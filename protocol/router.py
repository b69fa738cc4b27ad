"""A Zenoh router in this process: ``python -m protocol.router [--listen tcp/HOST:PORT]``.

Every other process of a run is a client of it.  It runs until SIGINT or SIGTERM.

Secure mode (see :mod:`protocol.security`): ``--secure DIR`` loads ``DIR/router.json5``
(written by ``python -m protocol.security init DIR ...``: the user/password dictionary, the
run's access control and, if made with ``--tls``, mutual TLS), or give the parts with
``--users FILE`` and ``--acl FILE``.  With access control on, every message the ACL refuses
and every connection refused for failed authentication is logged (one line per new kind, then
at 10, 100, ... times).  Not logged: a second session of a live Zenoh id (Zenoh refuses it
before authentication, as one link too many), nor a session that logs in with a pinned id
whose owner is not connected (it is admitted: README, "What is not protected").  A
``RUST_LOG`` in the environment replaces the log directives this needs
(``protocol.security.LOG_DIRECTIVES``), and then nothing is logged unless it includes them.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import zenoh

from protocol import security
from protocol.parser import Parser
from protocol.transport import (
    DEFAULT_ENDPOINT,
    Stopper,
    ZenohConfigError,
    add_transport_args,
    make_config,
    open_session,
    setup_logging,
    zenoh_reason,
)


def main(argv: list[str] | None = None) -> int:
    # about 60 lines: flags, the secure configuration, and the session kept in one place
    parser = Parser(prog="python -m protocol.router", description=__doc__)
    add_transport_args(parser, router=True)
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="another router to connect to (optional)",
    )
    g = parser.add_argument_group("secure mode")
    g.add_argument("--secure", metavar="DIR", help="use DIR/router.json5 (protocol.security)")
    g.add_argument("--users", metavar="FILE", help="user:password dictionary; clients must log in")
    g.add_argument("--acl", metavar="FILE", help="JSON5 file with an access_control section")
    g.add_argument(
        "--no-log-denials",
        action="store_true",
        help="do not log refused messages (logging them costs some speed)",
    )
    args = parser.parse_args(argv)
    log = setup_logging("router")
    stop = Stopper().install()
    config_file = args.zenoh_config
    if args.secure:
        if config_file:
            parser.error("--secure and --zenoh-config exclude each other")
        config_file = str(Path(args.secure) / security.ROUTER_FILE)
        if not os.path.exists(config_file):
            parser.error(f"{config_file} does not exist: run python -m protocol.security init")
    try:  # --listen, else the file's own endpoints (security init --listen writes some)
        listen = args.listen or file_listen(config_file) or [DEFAULT_ENDPOINT]
    except Exception as e:
        parser.error(f"cannot read {config_file}: {zenoh_reason(e)}")
    try:
        conf = make_config("router", connect=args.connect, listen=listen, config_file=config_file)
    except ZenohConfigError as e:
        parser.error(str(e))
    for flag, path in (("--users", args.users), ("--acl", args.acl)):
        if path and not Path(path).is_file():  # Zenoh's own word for it: "Is a directory"
            parser.error(f"{flag} {path}: no such file")
    try:
        if args.users:
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(args.users))
        if args.acl:
            acl = zenoh.Config.from_file(args.acl).get_json("access_control")
            conf.insert_json5("access_control", acl)
        acl_on = json.loads(conf.get_json("access_control")).get("enabled", False)
        auth_on = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) is not None
    except Exception as e:
        print(f"router: bad secure configuration: {zenoh_reason(e)}", file=sys.stderr)
        return 2
    denials = None
    if (acl_on or auth_on) and not args.no_log_denials:
        denials = security.DenialLog(log).install()
        zenoh.init_log_from_env_or(security.LOG_DIRECTIVES)
    session = open_session(conf, "router")
    try:
        log.info(
            "listening on %s (zid %s)%s%s",
            ", ".join(listen),
            session.info.zid(),
            ", authentication on" if auth_on else "",
            ", access control on" if acl_on else "",
        )
        print("router ready", flush=True)
        while not stop.wait(1.0):
            pass
    finally:
        session.close()
    if denials is not None:
        log.info("refusals: %s", denials.summary())
    log.info("stopped")
    return 0


def file_listen(config_file: str | None) -> list[str]:
    """The router endpoints a Zenoh config file listens on ([] without a file or endpoints):
    ``listen/endpoints`` as a list, or its ``router`` entry when given per mode."""
    if not config_file:
        return []
    eps = json.loads(zenoh.Config.from_file(config_file).get_json("listen/endpoints"))
    if isinstance(eps, dict):
        eps = eps.get("router", [])
    return [str(e) for e in eps] if isinstance(eps, list) else []


if __name__ == "__main__":
    sys.exit(main())
