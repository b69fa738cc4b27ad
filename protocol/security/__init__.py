"""Secure mode: per-process credentials, the router's access control, and throwaway TLS certs.

Everything a secure run needs is generated from its run id and agent count into one directory
(``python -m protocol.security init DIR --run-id R --n 7``): the rules, the files and the
commands are described in :mod:`protocol.security.cli`.  Parts: ``names`` (users and files),
``acl`` (what each user may do), ``certs`` (a throwaway CA), ``private`` (files of mode 0600),
``files`` (writing the material), ``denials`` (the router's log of refusals), ``cli`` (the
command line).
"""

from __future__ import annotations

from protocol.security.acl import acl, grants
from protocol.security.certs import have_cryptography, make_certs
from protocol.security.cli import main
from protocol.security.denials import LOG_DIRECTIVES, DenialLog
from protocol.security.files import Secure, apply, client_settings, init, nest, router_settings
from protocol.security.names import (
    ACL_FILE,
    AUTO_AGENT,
    CA_CERT,
    CERTS_DIR,
    RECORDER,
    ROUTER_CN,
    ROUTER_FILE,
    SPAWN,
    USERS_FILE,
    WORLD,
    agent_user,
    users_of,
)

__all__ = [
    "ACL_FILE",
    "AUTO_AGENT",
    "CA_CERT",
    "CERTS_DIR",
    "LOG_DIRECTIVES",
    "RECORDER",
    "ROUTER_CN",
    "ROUTER_FILE",
    "SPAWN",
    "USERS_FILE",
    "WORLD",
    "DenialLog",
    "Secure",
    "acl",
    "agent_user",
    "apply",
    "client_settings",
    "grants",
    "have_cryptography",
    "init",
    "main",
    "make_certs",
    "nest",
    "router_settings",
    "users_of",
]
