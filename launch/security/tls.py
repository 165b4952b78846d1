"""Certificates for mutual TLS on the routers' listeners (`fleet run --tls`).

Made with the `cryptography` package: a per-run CA (10 days), or over several hosts the
fleet's CA (`fleet keys`, launch/hosts/keys.py); a router certificate for 127.0.0.1 / localhost
and the launcher's listening address; one client certificate that every process of the run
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


def _certificate(subject: str, key, issuer_name, issuer_key, *, ca: bool, sans=(), usage=None, days: int = 10) -> x509.Certificate:
    now = dt.datetime.now(dt.timezone.utc)
    builder = (x509.CertificateBuilder().subject_name(_name(subject)).issuer_name(issuer_name).public_key(key.public_key())
               .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
               .not_valid_after(now + dt.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if sans:
        builder = builder.add_extension(x509.SubjectAlternativeName(list(sans)), critical=False)
    if usage is not None:
        builder = builder.add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
    return builder.sign(issuer_key, hashes.SHA256())


def _key_bytes(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _sans(hosts) -> list:
    sans = []
    for host in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            sans.append(x509.DNSName(host))
    return sans


@dataclass(frozen=True)
class CA:
    cert: x509.Certificate
    key: ec.EllipticCurvePrivateKey

    @property
    def cert_pem(self) -> str:
        return self.cert.public_bytes(serialization.Encoding.PEM).decode()

    def client_certificate(self, common_name: str) -> tuple[str, str]:
        """(certificate, private key) PEM of a TLS client certificate signed by this CA."""
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _certificate(common_name, key, self.cert.subject, self.key, ca=False, sans=[x509.DNSName("fleet-client")],
                            usage=ExtendedKeyUsageOID.CLIENT_AUTH)
        return cert.public_bytes(serialization.Encoding.PEM).decode(), _key_bytes(key).decode()


def make_ca(directory: Path, common_name: str = "fleet") -> CA:
    """The fleet's CA in `directory` (fleet-ca.pem, fleet-ca.key 0600), made on first use: it
    signs the hosts' certificates (`fleet keys`) and each run's router certificate (`--tls`)."""
    cert_path, key_path = directory / "fleet-ca.pem", directory / "fleet-ca.key"
    if cert_path.exists() and key_path.exists():
        return CA(x509.load_pem_x509_certificate(cert_path.read_bytes()),
                  serialization.load_pem_private_key(key_path.read_bytes(), password=None))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = _certificate(f"{common_name} CA", key, _name(f"{common_name} CA"), key, ca=True, days=3650)
    _write(cert_path, cert.public_bytes(serialization.Encoding.PEM), private=False)
    _write(key_path, _key_bytes(key), private=True)
    return CA(cert, key)


def make_tls(directory: Path, *, hosts: tuple[str, ...] = ("127.0.0.1", "localhost"), common_name: str = "fleet",
             ca: CA | None = None) -> TLSFiles:
    """A router certificate for `hosts` and a client certificate, signed by `ca` (a fleet's CA,
    for runs over several hosts) or by a new per-run CA."""
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    pem = serialization.Encoding.PEM
    if ca is None:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca = CA(_certificate(f"{common_name} run CA", ca_key, _name(f"{common_name} run CA"), ca_key, ca=True), ca_key)
    router_key = ec.generate_private_key(ec.SECP256R1())
    router = _certificate(f"{common_name} router", router_key, ca.cert.subject, ca.key, ca=False, sans=_sans(hosts),
                          usage=ExtendedKeyUsageOID.SERVER_AUTH)
    client_pem, client_key_pem = ca.client_certificate(f"{common_name} client")
    return TLSFiles(
        ca=_write(directory / "ca.pem", ca.cert.public_bytes(pem), private=False),
        router_cert=_write(directory / "router.pem", router.public_bytes(pem), private=False),
        router_key=_write(directory / "router.key", _key_bytes(router_key), private=True),
        client_cert=_write(directory / "client.pem", client_pem.encode(), private=False),
        client_key=_write(directory / "client.key", client_key_pem.encode(), private=True),
    )
