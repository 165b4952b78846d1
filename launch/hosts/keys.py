"""Host credentials for a fleet over several hosts (`fleet keys`) and the sealed channel
between the launcher and each host's daemon (`fleet host`).

`fleet keys B C [--dir DIR]` makes, once, in DIR (default ~/.config/formation-fleet/hosts,
mode 0700):
    fleet-ca.pem, fleet-ca.key   a certificate authority for `--tls` across hosts (the key stays
                                 on the launcher's host)
    B.host, C.host               one file per host (JSON, mode 0600): its name, a 32-byte secret,
                                 the CA certificate, and a TLS client certificate for the host
Copy B.host to host B (as an ssh key would be copied) and start `fleet host --name B --key
B.host --connect ...` there; the launcher reads every host's file from DIR.

From a host's secret come two keys (HMAC-SHA256 of fixed labels): the Zenoh password of the
user `host-B` (the launcher's router authenticates the daemon with it), and an AES-256-GCM key
that seals every message between the launcher and that daemon. Sealed messages are secret and
authenticated both ways (the direction and the host's name are the associated data, each
carries the run id and a sequence number that must grow), so per-run credentials reach only
their host, whatever the transport and whoever else shares the router.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
from dataclasses import dataclass
from pathlib import Path

import msgpack
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

from launch.security.access import write_private
from launch.security.tls import make_ca
from protocol.keys import NAME

TO_HOST, FROM_HOST = "to-host", "from-host"


def default_key_dir() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "formation-fleet" / "hosts"


class HostKeyError(ValueError):
    """A host key file that is missing or malformed (the message names the file)."""


class SealError(ValueError):
    """A sealed message that does not open: wrong key, tampered, or not sealed."""


@dataclass(frozen=True)
class HostKey:
    host: str
    secret: bytes
    ca_pem: str
    cert_pem: str
    key_pem: str

    def _derive(self, label: bytes) -> bytes:
        return hmac.new(self.secret, label, hashlib.sha256).digest()

    @property
    def zenoh_user(self) -> str:
        return f"host-{self.host}"

    @property
    def zenoh_password(self) -> str:
        return self._derive(b"formation-fleet zenoh password").hex()

    def seal(self, direction: str, message: dict) -> bytes:
        nonce = os.urandom(12)
        box = AESGCM(self._derive(b"formation-fleet channel")).encrypt(nonce, msgpack.packb(message), self._aad(direction))
        return msgpack.packb({"n": nonce, "c": box})

    def open(self, direction: str, payload: bytes) -> dict:
        try:
            outer = msgpack.unpackb(payload)
            plain = AESGCM(self._derive(b"formation-fleet channel")).decrypt(outer["n"], outer["c"], self._aad(direction))
            message = msgpack.unpackb(plain)
        except (InvalidTag, ValueError, TypeError, KeyError, msgpack.UnpackException) as error:
            raise SealError(f"a message on host {self.host}'s channel did not open ({type(error).__name__})") from None
        if not isinstance(message, dict):
            raise SealError("a sealed message that is not a map")
        return message

    def _aad(self, direction: str) -> bytes:
        return f"formation-fleet/{self.host}/{direction}".encode()


def make_keys(directory: Path, hosts: list[str]) -> list[Path]:
    """The CA (made on first use) and one key file per host; an existing host file is kept
    (delete it to make a new one: the copy on that host must be replaced too)."""
    for host in hosts:
        if not NAME.match(host):
            raise HostKeyError(f"host name {host!r} must be 1-64 characters of A-Z a-z 0-9 _ -")
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    ca = make_ca(directory)
    written = []
    for host in hosts:
        path = directory / f"{host}.host"
        if path.exists():
            continue
        cert_pem, key_pem = ca.client_certificate(f"fleet host {host}")
        write_private(path, json.dumps({"host": host, "secret": os.urandom(32).hex(), "ca": ca.cert_pem,
                                   "cert": cert_pem, "key": key_pem}) + "\n")
        written.append(path)
    return written


def load_key(path: Path) -> HostKey:
    try:
        data = json.loads(Path(path).read_text())
        return HostKey(host=data["host"], secret=bytes.fromhex(data["secret"]), ca_pem=data["ca"], cert_pem=data["cert"],
                       key_pem=data["key"])
    except FileNotFoundError:
        raise HostKeyError(f"{path}: no such host key file (make one with `fleet keys HOST`)") from None
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise HostKeyError(f"{path}: not a host key file ({type(error).__name__}: {error})") from None


def load_keys(directory: Path, hosts: list[str]) -> dict[str, HostKey]:
    keys = {host: load_key(directory / f"{host}.host") for host in hosts}
    for host, key in keys.items():
        if key.host != host:
            raise HostKeyError(f"{directory / f'{host}.host'} is host {key.host!r}'s key, not {host!r}'s")
    return keys
