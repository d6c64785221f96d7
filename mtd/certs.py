"""X.509 certificates for Zenoh mTLS: a deployment CA and one certificate per node.

Pure functions return PEM bytes; :func:`save_certs` is the only function that touches files.

Each node (router, plant, fusion, scheduler, each sensor process, attacker, ...) gets an ECDSA P-256
key and a certificate signed by the deployment CA whose subject common name is the node name: the
router's access-control list matches sessions by that common name (``cert_common_names``), so the
name *is* the identity the ACL grants rights to. Every certificate carries the subject alternative
names ``127.0.0.1`` and ``localhost`` (clients verify the router's name on connect) and the extended
key usages server and client auth (a node may be either end of a link).

Files written by :func:`save_certs` into ``DIR`` (mode 0700)::

    ca.pem             CA certificate (public; every node's root of trust)
    ca-key.pem         CA private key (keep it off the running machines, like root.key)
    <name>.pem         node certificate
    <name>-key.pem     node private key (PKCS#8 PEM), mode 0600

Exceptions
----------
::

    ValueError
    └── CertError      a bad name, or a file that cannot be written
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import os
import re
import stat
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

__all__ = [
    "CertError",
    "NodeCert",
    "CertBundle",
    "default_cert_names",
    "make_ca",
    "make_node_cert",
    "make_bundle",
    "save_certs",
    "common_name",
]

_NAME = re.compile(r"[a-z][a-z0-9]*([-_.][a-z0-9]+)*")
_DEFAULT_DAYS = 30


class CertError(ValueError):
    """A certificate name is invalid or a certificate file cannot be written."""


@dataclass(frozen=True)
class NodeCert:
    """One node's certificate and private key, both PEM. ``repr`` shows no key material."""

    name: str
    cert_pem: bytes
    key_pem: bytes = field(repr=False)


@dataclass(frozen=True)
class CertBundle:
    """A CA and the node certificates it signed."""

    ca_cert_pem: bytes
    ca_key_pem: bytes = field(repr=False)
    nodes: tuple[NodeCert, ...] = ()

    def node(self, name: str) -> NodeCert:
        for n in self.nodes:
            if n.name == name:
                return n
        raise KeyError(name)


def _check_name(name: str) -> str:
    if not isinstance(name, str) or len(name) > 64 or _NAME.fullmatch(name) is None:
        raise CertError(f"certificate name {name!r} must look like 'router', 'fusion' or 'sensors-a'")
    if name == "ca":
        raise CertError("'ca' is the name of the CA itself, not of a node")
    return name


def default_cert_names(sensor_processes: Sequence[str] = ("sensors-a", "sensors-b")) -> list[str]:
    """Node names of the standard deployment: router, plant, fusion, scheduler(s), sensor processes,
    attacker, operator, console, and the two security test attackers (noise, eavesdropper)."""
    return ["router", "plant", "fusion", "scheduler", "scheduler-b", *sensor_processes, "attacker",
            "operator", "console", "noise", "eavesdropper"]


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _validity(now: _dt.datetime | None, days: int) -> tuple[_dt.datetime, _dt.datetime]:
    if days <= 0:
        raise CertError(f"days must be positive, got {days}")
    start = (now or _dt.datetime.now(_dt.UTC)) - _dt.timedelta(minutes=5)  # clock skew
    return start, start + _dt.timedelta(days=days)


def make_ca(common: str = "mtd-ca", *, days: int = _DEFAULT_DAYS,
            now: _dt.datetime | None = None) -> tuple[bytes, bytes]:
    """A self-signed CA: ``(certificate PEM, private key PEM)``."""
    key = _new_key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common)])
    start, end = _validity(now, days)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return cert.public_bytes(serialization.Encoding.PEM), _key_pem(key)


def make_node_cert(name: str, ca_cert_pem: bytes, ca_key_pem: bytes, *, days: int = _DEFAULT_DAYS,
                   hosts: Sequence[str] = ("127.0.0.1", "localhost"),
                   now: _dt.datetime | None = None) -> NodeCert:
    """A node certificate with common name ``name``, signed by the CA, valid for ``hosts``."""
    _check_name(name)
    ca_cert = x509.load_pem_x509_certificate(ca_cert_pem)
    ca_key = serialization.load_pem_private_key(ca_key_pem, password=None)
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise CertError("the CA key must be an EC key made by make_ca")
    key = _new_key()
    sans: list[x509.GeneralName] = []
    for host in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            sans.append(x509.DNSName(host))
    start, end = _validity(now, days)
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False, key_cert_sign=False,
                                     crl_sign=False, content_commitment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                       critical=False)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return NodeCert(name, cert.public_bytes(serialization.Encoding.PEM), _key_pem(key))


def make_bundle(names: Sequence[str], *, days: int = _DEFAULT_DAYS, now: _dt.datetime | None = None) -> CertBundle:
    """A fresh CA and one certificate per name (names must be unique)."""
    names = [_check_name(n) for n in names]
    if len(set(names)) != len(names):
        raise CertError(f"certificate names must be unique, got {names}")
    ca_cert, ca_key = make_ca(days=days, now=now)
    return CertBundle(ca_cert, ca_key, tuple(make_node_cert(n, ca_cert, ca_key, days=days, now=now) for n in names))


def common_name(cert_pem: bytes) -> str:
    """Subject common name of a PEM certificate."""
    attrs = x509.load_pem_x509_certificate(cert_pem).subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


def _write(path: Path, content: bytes, mode: int, overwrite: bool) -> None:
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    target = path.with_name(path.name + ".tmp") if overwrite else path
    if overwrite:
        target.unlink(missing_ok=True)
    try:
        fd = os.open(target, flags, mode)
    except FileExistsError as exc:
        raise CertError(f"{path}: already exists; refusing to overwrite (pass overwrite=True)") from exc
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(content)
    except BaseException:
        target.unlink(missing_ok=True)
        raise
    if overwrite:
        os.replace(target, path)


def save_certs(directory: Path, bundle: CertBundle, *, overwrite: bool = False) -> list[Path]:
    """Write the bundle into ``directory`` (mode 0700): certificates 0644, private keys 0600.

    Returns the written paths. Refuses existing files unless ``overwrite``.
    """
    directory = Path(directory)
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    if stat.S_IMODE(directory.stat().st_mode) & 0o077:
        os.chmod(directory, 0o700)
    out = []
    items = [("ca", bundle.ca_cert_pem, bundle.ca_key_pem)] + [(n.name, n.cert_pem, n.key_pem) for n in bundle.nodes]
    for name, cert, key in items:
        _write(directory / f"{name}.pem", cert, 0o644, overwrite)
        _write(directory / f"{name}-key.pem", key, 0o600, overwrite)
        out += [directory / f"{name}.pem", directory / f"{name}-key.pem"]
    return out
