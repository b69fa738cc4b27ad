"""A throwaway certificate authority and per-process certificates, for mutual TLS.

The CA's private key lives only in memory while :func:`make_certs` signs: it is never written,
so the folder holds nothing that could sign another certificate, and a run that needs more
certificates makes a new CA (``certs DIR --force``, or ``init --tls`` again).
"""

from __future__ import annotations

import datetime
import ipaddress
from pathlib import Path
from typing import Any

from protocol.security.names import CA_CERT, ROUTER_CN
from protocol.security.private import private_dir, write_private

DAYS = 7  # how long the certificates are valid (from 5 minutes before they are made)


class MaterialExists(Exception):
    """A folder already holds generated material (another run's): pass ``force`` to replace it."""


def cert_files(out: Path) -> list[Path]:
    """The PEM files in ``out``: what :func:`make_certs` writes (an earlier run's too)."""
    return sorted(out.glob("*.pem")) if out.is_dir() else []


def make_certs(
    out: Path,
    names: list[str],
    days: int = DAYS,
    router_hosts: list[str] | None = None,
    force: bool = False,
) -> Path:
    """A throwaway CA and one key + certificate per name (CN = name) in ``out`` (mode 0700).

    The router's certificate is valid for 127.0.0.1, ::1, localhost and ``router_hosts``
    (names or IP addresses: the host clients name in ``--connect tls/HOST:PORT``).  A folder
    that already holds PEM files is refused (:class:`MaterialExists`) unless ``force``, which first
    deletes every ``*.pem`` in it, so no certificate or key of an earlier CA is left behind.
    The CA's key is not kept (module docstring).  Needs the ``cryptography`` package.
    """
    from cryptography.hazmat.primitives import serialization

    old = cert_files(out)
    if old and not force:
        raise MaterialExists(f"{out} already holds certificates ({old[0].name}, ...)")
    private_dir(out)
    for f in old:
        f.unlink()
    now = datetime.datetime.now(datetime.UTC)
    valid = (now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days))
    ca_key, ca = _ca(valid)
    (out / CA_CERT).write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for name in names:
        hosts = (
            ["localhost", "127.0.0.1", "::1", *(router_hosts or [])] if name == ROUTER_CN else []
        )
        key, cert = _leaf(name, hosts, ca_key, ca.subject, valid)
        _write_key(out / f"{name}-key.pem", key)
        (out / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return out


def _write_key(path: Path, key: Any) -> None:
    from cryptography.hazmat.primitives import serialization

    pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    write_private(path, pem)


def _ca(valid: tuple[datetime.datetime, datetime.datetime]) -> tuple[Any, Any]:
    """(key, self-signed certificate) of the run's throwaway CA."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "disagree throwaway CA")])
    usage = x509.KeyUsage(
        digital_signature=True,
        key_cert_sign=True,
        crl_sign=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        encipher_only=False,
        decipher_only=False,
    )
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid[0])
        .not_valid_after(valid[1])
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(usage, critical=True)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _leaf(
    name: str,
    hosts: list[str],
    ca_key: Any,
    ca_name: Any,
    valid: tuple[datetime.datetime, datetime.datetime],
) -> tuple[Any, Any]:
    """(key, certificate signed by the CA) for ``name``, also valid for ``hosts``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    sans: list[x509.GeneralName] = [x509.DNSName(name)]
    for host in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            sans.append(x509.DNSName(host))
    usage = x509.ExtendedKeyUsage(
        [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    )
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid[0])
        .not_valid_after(valid[1])
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(usage, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def have_cryptography() -> bool:
    try:
        import cryptography  # noqa: F401
    except ImportError:
        return False
    return True
