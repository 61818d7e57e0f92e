"""``swarm keys``: the swarm's certificate authority and one certificate per identity (swarmshape/security.py).

A keys folder (mode 0700) holds ``ca.crt`` and ``ca.key`` (the authority) and,
per identity, ``ROLE.crt`` and ``ROLE.key``; every private key is written 0600,
created exclusively (never through a file someone else made first). Keys are
ECDSA P-256, the certificates X.509 v3: the authority's is a CA that signs end
certificates only; an identity's names its role as common name (what the
routers' access control matches) and may authenticate as a TLS client, a
router's also as a server, with its host's names and addresses (and loopback)
as subject alternative names, which zenoh checks on connect.

A host receives ``ca.crt`` and its identities' files, never ``ca.key``: keep
that on the machine that issues. Rotation: ``swarm keys issue DIR ROLE --force``
makes a new key and certificate for one identity (restart its process);
a new authority (``swarm keys init`` in a new folder, everything issued again)
is how a lost key is revoked, since zenoh checks no revocation lists
(docs/security.md).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import stat
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from swarmshape.scenario import load
from swarmshape.security import ROLES_HELP, SecurityError, ca_cert_path, check_role, identities, is_router

CA_DAYS, ROLE_DAYS = 3650, 365
WARN_DAYS = 30  # `swarm keys list` flags what expires sooner
_SKEW = dt.timedelta(minutes=5)  # valid from a little before now: hosts' clocks differ
LOOPBACK = ("localhost", "127.0.0.1", "::1")  # every router's certificate names them: its own host's clients


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _write(path: Path, data: bytes, mode: int, force: bool) -> None:
    """Write ``data`` to ``path`` with ``mode`` from the start; with ``force`` replace it atomically."""
    tmp = path.with_name(f".{path.name}.tmp") if force else path
    if force:
        tmp.unlink(missing_ok=True)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    except FileExistsError:
        raise SecurityError(f"{path} exists (use --force to replace it)") from None
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    if force:
        os.replace(tmp, path)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _ca_dir(keys_dir: Path, need_key: bool = True) -> Path:
    """``keys_dir`` if it holds the authority: its certificate, and its key where it is to issue (a host's folder
    has the certificate only)."""
    keys_dir = Path(keys_dir)
    if not ca_cert_path(keys_dir).is_file() or (need_key and not (keys_dir / "ca.key").is_file()):
        raise SecurityError(f"no certificate authority in {keys_dir} (create it: swarm keys init {keys_dir})")
    return keys_dir


def init(keys_dir: Path, *, days: int = CA_DAYS, name: str | None = None, force: bool = False) -> Path:
    """Create the swarm's certificate authority in ``keys_dir`` (made 0700); returns the CA certificate's path."""
    keys_dir = Path(keys_dir)
    if days < 1:
        raise SecurityError(f"--days must be >= 1, got {days}")
    if not force and (keys_dir / "ca.key").exists():
        raise SecurityError(f"{keys_dir} already has a certificate authority (a new one invalidates every "
                            "certificate issued by the old: use --force, or another folder)")
    keys_dir.mkdir(parents=True, exist_ok=True)
    os.chmod(keys_dir, 0o700)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"swarmshape CA {name or keys_dir.name}")])
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - _SKEW).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write(keys_dir / "ca.key", _key_pem(key), 0o600, force)
    _write(ca_cert_path(keys_dir), cert.public_bytes(serialization.Encoding.PEM), 0o644, force)
    return ca_cert_path(keys_dir)


def _san(host: str, addresses: Sequence[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for a in dict.fromkeys([host, *addresses, *LOOPBACK]):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(a)))
        except ValueError:
            names.append(x509.DNSName(a))
    return x509.SubjectAlternativeName(names)


def issue(keys_dir: Path, role: str, *, days: int = ROLE_DAYS, addresses: Sequence[str] = (),
          force: bool = False) -> Path:
    """Issue identity ``role`` a new key and certificate signed by the authority in ``keys_dir``; returns the
    certificate's path. ``addresses``: a router's host names and IP addresses (loopback is always included)."""
    check_role(role)
    keys_dir = _ca_dir(keys_dir)
    if days < 1:
        raise SecurityError(f"--days must be >= 1, got {days}")
    if addresses and not is_router(role):
        raise SecurityError(f"--address is for routers (they are connected to); {role} only connects")
    ca_key = serialization.load_pem_private_key((keys_dir / "ca.key").read_bytes(), password=None)
    ca = x509.load_pem_x509_certificate(ca_cert_path(keys_dir).read_bytes())
    now = _now()
    not_after = min(now + dt.timedelta(days=days), ca.not_valid_after_utc)  # never outlive the authority
    key = ec.generate_private_key(ec.SECP256R1())
    usage = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if is_router(role) else [])
    b = (x509.CertificateBuilder()
         .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
         .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - _SKEW).not_valid_after(not_after)
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                      data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                      crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
         .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    if is_router(role):
        b = b.add_extension(_san(role.removeprefix("router-"), addresses), critical=False)
    cert = b.sign(ca_key, hashes.SHA256())
    _write(keys_dir / f"{role}.key", _key_pem(key), 0o600, force)
    _write(keys_dir / f"{role}.crt", cert.public_bytes(serialization.Encoding.PEM), 0o644, force)
    return keys_dir / f"{role}.crt"


@dataclass
class Entry:
    """One certificate of a keys folder, as ``swarm keys list`` shows it."""

    role: str
    not_after: dt.datetime | None
    problem: str = ""  # empty: usable

    def line(self, now: dt.datetime) -> str:
        if self.not_after is None:
            return f"{self.role:<16} {'-':<20} {'':>9}  {self.problem}"
        left = (self.not_after - now).total_seconds() / 86400
        status = self.problem or (f"expires in {left:.0f} days" if left < WARN_DAYS else "ok")
        return f"{self.role:<16} {self.not_after:%Y-%m-%d %H:%M} UTC {left:9.1f}  {status}"


def entries(keys_dir: Path, now: dt.datetime | None = None) -> list[Entry]:
    """Every certificate in ``keys_dir``, the authority's first, each checked: signed by this authority, within its
    validity, its key present, matching and private to its owner."""
    keys_dir = _ca_dir(keys_dir, need_key=False)
    now = now or _now()
    ca = x509.load_pem_x509_certificate(ca_cert_path(keys_dir).read_bytes())
    out = []
    for crt in [ca_cert_path(keys_dir), *sorted(p for p in keys_dir.glob("*.crt") if p.name != "ca.crt")]:
        role = crt.stem
        try:
            cert = x509.load_pem_x509_certificate(crt.read_bytes())
        except ValueError:
            out.append(Entry(role, None, "not a PEM certificate"))
            continue
        e = Entry("ca" if crt.name == "ca.crt" else role, cert.not_valid_after_utc)
        e.problem = _problem(cert, ca, keys_dir / f"{role}.key", e.role, now)
        out.append(e)
    return out


def _problem(cert: x509.Certificate, ca: x509.Certificate, key_path: Path, role: str, now: dt.datetime) -> str:
    if role != "ca":
        try:
            check_role(role)
        except SecurityError:
            return "not an identity of the swarm"
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        if not cn or cn[0].value != role:
            return "its common name is not its file name"
        try:
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature):
            return "not signed by this authority"
    if now >= cert.not_valid_after_utc:
        return "EXPIRED"
    if now < cert.not_valid_before_utc:
        return "not valid yet"
    if not key_path.is_file():
        return "no key (a host that only verifies needs none; one that presents it does)" if role == "ca" \
            else "no key"
    if stat.S_IMODE(key_path.stat().st_mode) & 0o077:
        return f"key readable by others (chmod 600 {key_path})"
    key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    if key.public_key().public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo) \
            != cert.public_key().public_bytes(serialization.Encoding.DER,
                                              serialization.PublicFormat.SubjectPublicKeyInfo):
        return "key does not match the certificate"
    return ""


def check_usable(keys_dir: Path, roles: Sequence[str], until: dt.datetime) -> None:
    """Raise SecurityError unless every identity of ``roles`` has a usable certificate that lasts ``until``."""
    found = {e.role: e for e in entries(keys_dir)}
    bad = []
    for role in ["ca", *roles]:
        e = found.get(role)
        if e is None:
            bad.append(f"{role}: missing (swarm keys issue {keys_dir} {role})")
        elif e.problem and not (role == "ca" and e.problem.startswith("no key")):
            bad.append(f"{role}: {e.problem}")
        elif e.not_after is not None and e.not_after < until:
            bad.append(f"{role}: expires {e.not_after:%Y-%m-%d %H:%M} UTC, before the run would end")
    if bad:
        raise SecurityError(f"keys in {keys_dir} are not ready:\n  " + "\n  ".join(bad))


def provide(keys_dir: Path, roles: Sequence[str], addresses: dict[str, Sequence[str]] | None = None) -> list[str]:
    """Issue each identity of ``roles`` that ``keys_dir`` lacks (a router with its ``addresses``); returns the ones
    issued. Then every one must be usable now; without the authority's key, a missing one is an error naming the
    command that makes it."""
    issued = []
    if (keys_dir / "ca.key").is_file():
        for role in roles:
            if not (keys_dir / f"{role}.crt").exists():
                issue(keys_dir, role, addresses=(addresses or {}).get(role, ()))
                issued.append(role)
    check_usable(keys_dir, roles, _now())
    return issued


def run_authority(keys_dir: Path, roles: Sequence[str], name: str) -> Path:
    """A new authority in ``keys_dir`` and every identity of ``roles`` issued by it: how ``swarm run`` secures a
    run on one host when the scenario names no keys. The files of an earlier run there are replaced."""
    init(keys_dir, name=name, force=True)
    for role in roles:
        issue(keys_dir, role, force=True)
    return keys_dir


# ----------------------------------------------------------------------------- command line
def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keys", help="the swarm's certificate authority and per-identity certificates",
                       description="Create the swarm's certificate authority, issue a certificate per identity "
                                   f"({ROLES_HELP}), list what exists and when it expires (docs/security.md).")
    ks = p.add_subparsers(dest="keys_command", metavar="ACTION", required=True)
    i = ks.add_parser("init", help="create the certificate authority in DIR (mode 0700)")
    i.add_argument("dir", type=Path)
    i.add_argument("--days", type=int, default=CA_DAYS, help=f"validity (default {CA_DAYS})")
    i.add_argument("--name", help="the authority's name (default: the folder's)")
    i.add_argument("--force", action="store_true", help="replace an existing authority (reissue everything then)")
    s = ks.add_parser("issue", help="issue an identity a key and certificate",
                      description=f"ROLE: {ROLES_HELP}; or --scenario S for every identity a one-host run of S needs "
                                  "that DIR does not have yet.")
    s.add_argument("dir", type=Path)
    s.add_argument("role", nargs="*", help=ROLES_HELP)
    s.add_argument("--scenario", help="issue every missing identity a one-host `swarm run` of this scenario needs")
    s.add_argument("--days", type=int, default=ROLE_DAYS, help=f"validity (default {ROLE_DAYS})")
    s.add_argument("--address", action="append", default=[],
                   help="a router's host name or IP address clients connect to (repeatable; loopback is always in)")
    s.add_argument("--force", action="store_true", help="replace an existing identity (rotation)")
    ls = ks.add_parser("list", help="what DIR holds and when it expires (exit 1 if anything is unusable)")
    ls.add_argument("dir", type=Path)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    if args.keys_command == "init":
        path = init(args.dir, days=args.days, name=args.name, force=args.force)
        print(f"keys: certificate authority {path} (key {args.dir / 'ca.key'}: keep it on this machine)")
        return 0
    if args.keys_command == "issue":
        roles = list(args.role)
        if args.scenario is not None:
            roles += [r for r in identities(load(args.scenario)) if not (args.dir / f"{r}.crt").exists()]
        if not roles:
            raise SecurityError("name the identities to issue, or give --scenario (nothing is missing there)")
        for role in roles:
            print(f"keys: issued {issue(args.dir, role, days=args.days, addresses=args.address, force=args.force)}")
        return 0
    now = _now()
    found = entries(args.dir, now)
    print(f"{'identity':<16} {'expires':<24} {'days left':>9}  status")
    for e in found:
        print(e.line(now))
    bad = [e for e in found if e.problem and not (e.role == "ca" and e.problem.startswith("no key"))]
    if bad:
        print(f"keys: {len(bad)} unusable: {', '.join(e.role for e in bad)}", file=sys.stderr)
    return 1 if bad else 0
