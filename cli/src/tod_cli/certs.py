"""``tod certs generate --out DIR``: the PKI of the Zenoh mesh (TLS, mutual TLS, access control by role).

Writes, PEM, into ``DIR`` (created 0700; private keys 0600, certificates 0644):

- ``ca.crt`` / ``ca.key``: a private CA (ECDSA P-256). The CA key signs everything
  below and is needed only to issue more: keep it off the hosts (compose mounts only
  ``ca.crt`` and each service's own pair).
- ``router.crt`` / ``router.key``: the zenohd router's server certificate, SAN
  ``zenohd`` (the compose service), ``localhost``, ``127.0.0.1`` and ``::1`` plus any
  ``--router-name``.
- ``<role>.crt`` / ``<role>.key`` for each role of :data:`tod_common.zenoh_io.ROLES`
  (``operator``, ``vehicle``, ``mitm``, ``detector``, ``infrastructure``,
  ``attack-control``): client certificates whose subject common name *is* the role;
  the router's access control (:func:`tod_common.zenoh_io.acl_config`) grants by it.
  ``vehicle`` is the fleet simulator's identity (one process simulates many vans);
- ``vehicle.<id>.crt`` / ``.key`` for each ``--vehicle ID``: a real vehicle's own
  identity, allowed to publish only its own ``tod/<id>/telemetry/raw``.

With ``--tokens`` also ``mitm-token`` and ``detector-token`` (0600): random bearer tokens
for the REST writes (``TOD_MITM_TOKEN_FILE`` / ``TOD_DETECTOR_TOKEN_FILE``, compose secrets).

Existing files are never overwritten unless ``--force`` (a CA replaced by accident
locks every service out). Exit codes: 0 written, 2 bad usage or files in the way.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import secrets
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from tod_common.zenoh_io import ROLES, vehicle_identity
from tod_proto.keys import valid_vehicle_id

ROUTER_NAMES = ("zenohd", "localhost", "127.0.0.1", "::1")
KEY_MODE = 0o600
CERT_MODE = 0o644


@dataclass(frozen=True, slots=True)
class Issued:
    """A certificate and its private key, PEM."""

    name: str  # file stem: ca, router, operator, vehicle.van-1 ...
    cert_pem: bytes
    key_pem: bytes


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "PCADS"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _san(names: Sequence[str]) -> x509.SubjectAlternativeName:
    out: list[x509.GeneralName] = []
    for n in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return x509.SubjectAlternativeName(out)


class Authority:
    """A CA that issues the router and client certificates (pure apart from key generation)."""

    def __init__(self, days: int, now: dt.datetime | None = None) -> None:
        self.now = now or dt.datetime.now(dt.UTC)
        self.days = days
        self.key = _key()
        name = _name("PCADS Zenoh CA")
        self.cert = (
            x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(self.key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(self.now - dt.timedelta(minutes=5))
            .not_valid_after(self.now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(self.key.public_key()), critical=False)
            .sign(self.key, hashes.SHA256())
        )

    def issued(self) -> Issued:
        return Issued("ca", self.cert.public_bytes(serialization.Encoding.PEM), _pem_key(self.key))

    def issue(self, name: str, cn: str, *, server_names: Sequence[str] = (), days: int | None = None) -> Issued:
        """A leaf certificate: a server one (``serverAuth``, SAN ``server_names``) or a client one (``clientAuth``)."""
        key = _key()
        usage = [ExtendedKeyUsageOID.SERVER_AUTH] if server_names else [ExtendedKeyUsageOID.CLIENT_AUTH]
        b = (
            x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(self.cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(self.now - dt.timedelta(minutes=5))
            .not_valid_after(self.now + dt.timedelta(days=min(days or self.days, self.days)))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()), critical=False)
        )
        if server_names:
            b = b.add_extension(_san(server_names), critical=False)
        cert = b.sign(self.key, hashes.SHA256())
        return Issued(name, cert.public_bytes(serialization.Encoding.PEM), _pem_key(key))


def issue_all(days: int, vehicles: Sequence[str] = (), router_names: Sequence[str] = ()) -> list[Issued]:
    """CA, router and one client certificate per role (and per ``vehicles`` id), in memory."""
    ca = Authority(days)
    names = list(dict.fromkeys([*ROUTER_NAMES, *router_names]))
    out = [ca.issued(), ca.issue("router", "zenohd", server_names=names)]
    out += [ca.issue(role, role) for role in ROLES]
    out += [ca.issue(vehicle_identity(v), vehicle_identity(v)) for v in vehicles]
    return out


def files_of(issued: Sequence[Issued]) -> list[str]:
    return [f"{i.name}.{ext}" for i in issued for ext in ("crt", "key")]


def _write(path: Path, data: bytes, mode: int, force: bool) -> None:
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    fd = os.open(path, flags, mode)
    try:
        os.fchmod(fd, mode)  # an existing file keeps its mode on O_TRUNC; the umask may narrow a new one
        os.write(fd, data)
    finally:
        os.close(fd)


TOKEN_FILES = ("mitm-token", "detector-token")


def write_all(out: Path, issued: Sequence[Issued], force: bool = False, tokens: bool = False) -> list[Path]:
    """Write every pair into ``out`` (keys 0600, certs 0644), and with ``tokens`` a random bearer token per
    REST service (0600); refuses files in the way unless ``force``."""
    out.mkdir(mode=0o700, parents=True, exist_ok=True)
    names = [*files_of(issued), *(TOKEN_FILES if tokens else ())]
    in_the_way = [f for f in names if (out / f).exists()]
    if in_the_way and not force:
        raise FileExistsError(f"{out}: {', '.join(in_the_way[:6])} exist (use --force to replace them)")
    written = []
    for i in issued:
        _write(out / f"{i.name}.key", i.key_pem, KEY_MODE, force)
        _write(out / f"{i.name}.crt", i.cert_pem, CERT_MODE, force)
        written += [out / f"{i.name}.crt", out / f"{i.name}.key"]
    for name in TOKEN_FILES if tokens else ():
        _write(out / name, (secrets.token_urlsafe(32) + "\n").encode(), KEY_MODE, force)
        written.append(out / name)
    return written


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tod certs", description="Certificates of the Zenoh mesh (TLS, mTLS, ACL roles)")
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="write a CA, the router's and one client certificate per role")
    g.add_argument("--out", type=Path, required=True, help="directory to write into (created 0700)")
    g.add_argument("--days", type=int, default=365, help="validity of every certificate, days (default 365)")
    g.add_argument("--vehicle", action="append", default=[], metavar="ID",
                   help="also a certificate of this vehicle's own identity (repeatable)")
    g.add_argument("--router-name", action="append", default=[], metavar="NAME",
                   help="another DNS name or IP address of the router (repeatable)")
    g.add_argument("--tokens", action="store_true", help="also write mitm-token and detector-token (REST writes)")
    g.add_argument("--force", action="store_true", help="replace existing files (a new CA: re-issue everything)")
    return p


def certs_main(argv: list[str]) -> int:
    try:
        ns = _parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else 2
    bad = [v for v in ns.vehicle if not valid_vehicle_id(v)]
    if bad:
        print(f"error: invalid vehicle id {bad[0][:80]!r} (must match [A-Za-z0-9_-]{{1,64}})", file=sys.stderr)
        return 2
    if not 1 <= ns.days <= 3650:
        print("error: --days must be 1..3650", file=sys.stderr)
        return 2
    try:
        written = write_all(ns.out, issue_all(ns.days, ns.vehicle, ns.router_name), force=ns.force, tokens=ns.tokens)
    except (FileExistsError, NotADirectoryError, PermissionError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(written)} files to {ns.out} (CA, router, {', '.join(ROLES)}"
          + (f", {len(ns.vehicle)} vehicle identities" if ns.vehicle else "") + "); keys are 0600, "
          "keep ca.key off the hosts")
    return 0


def main() -> int:
    return certs_main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
