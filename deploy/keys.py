"""`skyflock keys`: a swarm's credentials, made with the `cryptography` package.

`init` writes a certificate authority, one router certificate (`router-0`, its addresses as
subject alternative names), one client certificate per agent (common name `agent-ID`) and one
each for the world, the operator and the read-only monitors, in the layout of
`protocol.security`. `add-agent` and `add-router` issue one more from the same authority;
`revoke` deletes an agent's credentials and marks its id revoked in `swarm.json`, so that the
routers, restarted, build their access control without it (its old certificate still passes
TLS but may do nothing: default deny) and the id is never issued again.

Private keys (ECDSA P-256) are written with mode 0600, created exclusively (an existing file is
never overwritten in place), and never printed or logged; only paths are.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from protocol.errors import ConfigError
from protocol.security import CA_CERT, CA_KEY, CERT, KEY, MANIFEST, ROLES, Manifest, agent_name

__all__ = ["DEFAULT_ROUTER_ADDRESSES", "add_agent", "add_router", "init_keys", "revoke_agent"]

DEFAULT_ROUTER_ADDRESSES = ("127.0.0.1", "localhost")
MAX_AGENTS = 10_000
CA_DAYS = 3650
LEAF_DAYS = 825


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(cert.public_bytes(serialization.Encoding.PEM))


def _name(cn: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "skyflock swarm"),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]
    )


def _san(addresses: Sequence[str]) -> x509.SubjectAlternativeName:
    out: list[x509.GeneralName] = []
    for a in addresses:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(a)))
        except ValueError:
            out.append(x509.DNSName(a))
    return x509.SubjectAlternativeName(out)


def _check_addresses(addresses: Sequence[str]) -> list[str]:
    out = []
    for a in addresses:
        try:
            ipaddress.ip_address(a)
        except ValueError:
            labels = a.split(".")
            ok = all(lab and len(lab) <= 63 and lab.replace("-", "").isalnum() for lab in labels)
            if not ok or len(a) > 253:
                raise ConfigError("--router-address", "an IP address or a host name", a) from None
        out.append(a)
    if not out:
        raise ConfigError("--router-address", "at least one address", list(addresses))
    return out


class _Authority:
    def __init__(self, cert: x509.Certificate, key: ec.EllipticCurvePrivateKey) -> None:
        self.cert, self.key = cert, key

    @classmethod
    def create(cls) -> _Authority:
        key = ec.generate_private_key(ec.SECP256R1())
        now = dt.datetime.now(dt.UTC)
        name = _name("skyflock swarm authority")
        cert = (
            x509.CertificateBuilder()
            .subject_name(name)
            .issuer_name(name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=CA_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    key_cert_sign=True,
                    crl_sign=True,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), False)
            .sign(key, hashes.SHA256())
        )
        return cls(cert, key)

    @classmethod
    def load(cls, directory: Path) -> _Authority:
        try:
            cert = x509.load_pem_x509_certificate((directory / CA_CERT).read_bytes())
            key = serialization.load_pem_private_key((directory / CA_KEY).read_bytes(), None)
        except (OSError, ValueError) as exc:
            raise ConfigError(
                "DIR", f"a credentials directory with {CA_CERT} and {CA_KEY}", f"{directory}"
            ) from exc
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise ConfigError("DIR", f"an ECDSA key in {CA_KEY}", type(key).__name__)
        return cls(cert, key)

    def issue(self, directory: Path, cn: str, addresses: Sequence[str] = ()) -> Path:
        """DIR/CN/cert.pem and key.pem: a leaf certificate for `cn` (a server too with
        `addresses`, its subject alternative names)."""
        key = ec.generate_private_key(ec.SECP256R1())
        now = dt.datetime.now(dt.UTC)
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
        if addresses:
            usages.append(ExtendedKeyUsageOID.SERVER_AUTH)
        builder = (
            x509.CertificateBuilder()
            .subject_name(_name(cn))
            .issuer_name(self.cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=LEAF_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()), False
            )
        )
        # Every certificate names itself (rustls wants a subject alternative name on a server).
        builder = builder.add_extension(_san(list(addresses) or [cn]), critical=False)
        cert = builder.sign(self.key, hashes.SHA256())
        folder = directory / cn
        folder.mkdir(mode=0o700)
        _write_key(folder / KEY, key)
        _write_cert(folder / CERT, cert)
        return folder


def _agents_count(n: object) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_AGENTS:
        raise ConfigError("--agents", f"an int in 1..{MAX_AGENTS}", n)
    return n


def _agent_id(agent_id: object) -> int:
    if isinstance(agent_id, bool) or not isinstance(agent_id, int) or agent_id < 0:
        raise ConfigError("ID", "an agent id, an int >= 0", agent_id)
    return agent_id


def init_keys(
    directory: Path,
    agents: int,
    router_addresses: Sequence[str] = DEFAULT_ROUTER_ADDRESSES,
    *,
    force: bool = False,
) -> Manifest:
    """Make a swarm's credentials in `directory` (created, mode 0700). An existing non-empty
    directory is refused, unless `force` and it is a credentials directory (then replaced)."""
    n = _agents_count(agents)
    addresses = _check_addresses(router_addresses)
    if directory.exists():
        if not directory.is_dir():
            raise ConfigError("DIR", "a directory to create", str(directory))
        if any(directory.iterdir()):
            if not force:
                raise ConfigError(
                    "DIR",
                    "a new or empty directory (or --force to replace credentials)",
                    str(directory),
                )
            if not (directory / MANIFEST).is_file():
                raise ConfigError(
                    "--force",
                    f"a credentials directory (with {MANIFEST}) to replace",
                    str(directory),
                )
            shutil.rmtree(directory)
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    ca = _Authority.create()
    _write_key(directory / CA_KEY, ca.key)
    _write_cert(directory / CA_CERT, ca.cert)
    ca.issue(directory, "router-0", addresses)
    for role in ROLES:
        ca.issue(directory, role)
    for i in range(n):
        ca.issue(directory, agent_name(i))
    manifest = Manifest(tuple(range(n)), (), {"router-0": addresses})
    (directory / MANIFEST).write_text(manifest.to_json(), encoding="utf-8")
    return manifest


def add_agent(directory: Path, agent_id: int) -> Path:
    """Issue agent `agent_id`'s credentials (a new aircraft); restart the routers afterwards."""
    i = _agent_id(agent_id)
    manifest = Manifest.load(directory)
    if i in manifest.revoked:
        raise ConfigError("ID", "an id never revoked (a revoked id stays revoked)", i)
    if i in manifest.agents or (directory / agent_name(i)).exists():
        raise ConfigError("ID", "an id not yet in the swarm", i)
    folder = _Authority.load(directory).issue(directory, agent_name(i))
    new = Manifest(tuple(sorted({*manifest.agents, i})), manifest.revoked, manifest.routers)
    (directory / MANIFEST).write_text(new.to_json(), encoding="utf-8")
    return folder


def add_router(directory: Path, addresses: Sequence[str]) -> str:
    """Issue the next router's certificate (`router-K`) for `addresses`; returns its name."""
    checked = _check_addresses(addresses)
    manifest = Manifest.load(directory)
    k = len(manifest.routers)
    while f"router-{k}" in manifest.routers or (directory / f"router-{k}").exists():
        k += 1
    name = f"router-{k}"
    _Authority.load(directory).issue(directory, name, checked)
    routers = {**manifest.routers, name: checked}
    new = Manifest(manifest.agents, manifest.revoked, routers)
    (directory / MANIFEST).write_text(new.to_json(), encoding="utf-8")
    return name


def revoke_agent(directory: Path, agent_id: int) -> None:
    """Take agent `agent_id` out of the swarm: its folder deleted, its id revoked for good."""
    i = _agent_id(agent_id)
    manifest = Manifest.load(directory)
    if i not in manifest.agents:
        raise ConfigError("ID", "an agent of the swarm", i)
    shutil.rmtree(directory / agent_name(i), ignore_errors=True)
    agents = tuple(a for a in manifest.agents if a != i)
    new = Manifest(agents, tuple(sorted({*manifest.revoked, i})), manifest.routers)
    (directory / MANIFEST).write_text(new.to_json(), encoding="utf-8")
