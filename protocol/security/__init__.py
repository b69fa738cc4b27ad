"""Secure mode: per-process credentials, the router's access control, and throwaway TLS certs.

In secure mode the router authenticates every process and enforces, per process, which keys
it may publish on and subscribe to (Zenoh's ``access_control``).  Everything is generated from
the run id and the agent count into one directory::

    python -m protocol.security init DIR --run-id R --n 7 [--tls] [--auto-agents]
    python -m protocol.security certs DIR --agents 7        # only the TLS material

which writes

* ``users.txt``: the router's user/password dictionary (``user:password`` a line), one user
  per process: ``world``, ``recorder``, ``spawn`` (the supervisor, and test observers),
  ``agent-0`` ... ``agent-<n-1>`` and, with ``--auto-agents``, a shared ``agent`` user;
* ``acl.json5``: the access-control rules (default deny), see :func:`acl`;
* ``router.json5``: the router's Zenoh config (dictionary, ACL, and TLS with ``--tls``);
* ``<user>.json5``: one Zenoh config per process, its own user and password (and its own
  client certificate with ``--tls``), to pass with ``--zenoh-config``.

The ACL holds only on the router; a client is policed because, with scouting off, the router
is its only way to the others.  The subjects match by username (user/password
authentication); with TLS they additionally must present a certificate signed by the run's CA
(mutual TLS), and a subject can match by the certificate's common name instead
(``cert_common_names``, see :func:`acl`).

Rules, with ``i`` an agent and every key under ``flock/<run>/``:

* agent ``i``: put ``command/i`` and ``telemetry/i``; subscribe ``beacon/i``; liveliness
  token ``presence/agent/i``; query ``join``;
* world: put ``beacon/*``, ``state``, ``progress``, ``lifecycle/*``; subscribe
  ``command/*``; queryable and replies on ``join``; token ``presence/world``;
* recorder: put ``summary``; subscribe ``state``, ``telemetry/*``, ``lifecycle/*``,
  ``beacon/*``, ``command/*``; token ``presence/recorder``;
* spawn: subscribe ``progress``, ``lifecycle/*``, ``summary`` (not ``state``: only the
  recorder sees positions);

plus liveliness subscriptions: agents on ``presence/world``, the world on
``presence/agent/*`` and ``presence/recorder``, the recorder on ``presence/world``.  Each
ingress permission is mirrored by the matching egress one (the router delivers a beacon to
agent ``i`` only on ``beacon/i``).  Anything else is denied, and the router logs each denial.
"""

from __future__ import annotations

from protocol.security.acl import acl, grants
from protocol.security.certs import have_cryptography, make_certs
from protocol.security.denials import LOG_DIRECTIVES, DenialLog
from protocol.security.files import Secure, apply, client_settings, init, nest, router_settings
from protocol.security.names import (
    ACL_FILE,
    AUTO_AGENT,
    CA_CERT,
    CA_KEY,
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
    "CA_KEY",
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
    "make_certs",
    "nest",
    "router_settings",
    "users_of",
]
