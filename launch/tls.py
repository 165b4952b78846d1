"""A per-run certificate authority for mutual TLS on the router's listener (`fleet run --tls`).

Made with the `cryptography` package: a CA (10 days), a router certificate for 127.0.0.1 /
localhost (or the names given), and one client certificate that every process of the run
presents. Keys are written with mode 0600 into <run dir>/tls/.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID


@dataclass(frozen=True)
class TLSFiles:
    ca: Path
    router_cert: Path
    router_key: Path
    client_cert: Path
    client_key: Path

    def client_config(self) -> dict:
        """The transport/link/tls section of a client configuration."""
        return {"root_ca_certificate": str(self.ca), "connect_certificate": str(self.client_cert),
                "connect_private_key": str(self.client_key), "enable_mtls": True}

    def router_config(self) -> dict:
        return {"root_ca_certificate": str(self.ca), "listen_certificate": str(self.router_cert),
                "listen_private_key": str(self.router_key), "enable_mtls": True}


def _write(path: Path, data: bytes, private: bool) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    return path


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _certificate(subject: str, key, issuer_name, issuer_key, *, ca: bool, sans=(), usage=None) -> x509.Certificate:
    now = dt.datetime.now(dt.timezone.utc)
    builder = (x509.CertificateBuilder().subject_name(_name(subject)).issuer_name(issuer_name).public_key(key.public_key())
               .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
               .not_valid_after(now + dt.timedelta(days=10))
               .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if sans:
        builder = builder.add_extension(x509.SubjectAlternativeName(list(sans)), critical=False)
    if usage is not None:
        builder = builder.add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
    return builder.sign(issuer_key, hashes.SHA256())


def make_tls(directory: Path, *, hosts: tuple[str, ...] = ("127.0.0.1", "localhost"), common_name: str = "fleet") -> TLSFiles:
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    pem = serialization.Encoding.PEM

    def key_bytes(key):
        return key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = _certificate(f"{common_name} run CA", ca_key, _name(f"{common_name} run CA"), ca_key, ca=True)
    sans = []
    for host in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            sans.append(x509.DNSName(host))
    router_key = ec.generate_private_key(ec.SECP256R1())
    router = _certificate(f"{common_name} router", router_key, ca.subject, ca_key, ca=False, sans=sans, usage=ExtendedKeyUsageOID.SERVER_AUTH)
    client_key = ec.generate_private_key(ec.SECP256R1())
    client = _certificate(f"{common_name} client", client_key, ca.subject, ca_key, ca=False, sans=[x509.DNSName("fleet-client")],
                          usage=ExtendedKeyUsageOID.CLIENT_AUTH)
    return TLSFiles(
        ca=_write(directory / "ca.pem", ca.public_bytes(pem), private=False),
        router_cert=_write(directory / "router.pem", router.public_bytes(pem), private=False),
        router_key=_write(directory / "router.key", key_bytes(router_key), private=True),
        client_cert=_write(directory / "client.pem", client.public_bytes(pem), private=False),
        client_key=_write(directory / "client.key", key_bytes(client_key), private=True),
    )
