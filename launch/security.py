"""Per-run credentials and the router's access control (README "Failure behaviour and security").

For each run the launcher makes one Zenoh user per robot (`robot-<id>`), one for the world,
one for the recorder, one for itself and a read-only `observer`, with random passwords, and a
router configuration with user-password authentication and access control, deny by default:

    everyone           may subscribe to the run's keys (data and liveliness) and receive them
    world              may put on fleet/<run>/world/** and declare its own liveliness token
    robot-<j>          may put on fleet/<run>/robot/<j>/** and declare only its own token
    recorder           may declare its own token (so the world can wait for it); no puts
    launcher, observer may only subscribe

Everything is written into <run dir>/security/ with mode 0600: the password dictionary, the
router's configuration, one credentials file per user (JSON: user, password) and
observer.json5, a complete Zenoh client configuration for watching the run live with any
Zenoh tool.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Security:
    directory: Path
    router_config: Path
    credentials: dict[str, Path]  # user -> credentials file
    observer_config: Path

    def for_robot(self, robot_id: str) -> Path:
        return self.credentials[f"robot-{robot_id}"]


def _private(path: Path, text: str) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)
    return path


def access_control(run: str, robot_ids: list[str]) -> dict:
    """The router's access_control section for one run."""
    prefix = f"fleet/{run}"
    everything = [f"{prefix}/**"]

    def rule(rule_id, flows, messages, keys):
        return {"id": rule_id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}

    rules = [
        rule("subscribe", ["ingress"], ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], everything),
        rule("receive", ["egress"], ["put", "delete", "declare_subscriber", "declare_liveliness_subscriber", "liveliness_token",
                                     "liveliness_query", "reply"], everything),
        rule("world-put", ["ingress"], ["put"], [f"{prefix}/world/**"]),
        rule("world-token", ["ingress"], ["liveliness_token"], [f"{prefix}/alive/world/**"]),
        rule("recorder-token", ["ingress"], ["liveliness_token"], [f"{prefix}/alive/recorder/**"]),
    ]
    users = ["world", "recorder", "launcher", "observer", *(f"robot-{r}" for r in robot_ids)]
    policies = [
        {"id": "everyone", "rules": ["subscribe", "receive"], "subjects": users},
        {"id": "world", "rules": ["world-put", "world-token"], "subjects": ["world"]},
        {"id": "recorder", "rules": ["recorder-token"], "subjects": ["recorder"]},
    ]
    for r in robot_ids:
        rules += [rule(f"robot-{r}-put", ["ingress"], ["put"], [f"{prefix}/robot/{r}/**"]),
                  rule(f"robot-{r}-token", ["ingress"], ["liveliness_token"], [f"{prefix}/alive/robot/{r}/**"])]
        policies.append({"id": f"robot-{r}", "rules": [f"robot-{r}-put", f"robot-{r}-token"], "subjects": [f"robot-{r}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [{"id": u, "usernames": [u]} for u in users], "policies": policies}


def make_security(run_dir: Path, run: str, robot_ids: list[str], endpoint: str, tls: dict | None = None,
                  router_tls: dict | None = None) -> Security:
    """Credentials and configurations; `tls`/`router_tls`: the client's and the router's
    transport/link/tls sections when the listener is on TLS."""
    directory = run_dir / "security"
    directory.mkdir(mode=0o700, exist_ok=True)
    users = ["world", "recorder", "launcher", "observer", *(f"robot-{r}" for r in robot_ids)]
    passwords = {u: secrets.token_urlsafe(24) for u in [*users, "router"]}
    dictionary = _private(directory / "passwords.txt", "".join(f"{u}:{passwords[u]}\n" for u in users))
    router = {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": "router", "password": passwords["router"], "dictionary_file": str(dictionary.resolve())}}},
        "access_control": access_control(run, robot_ids),
    }
    if router_tls is not None:
        router["transport"]["link"] = {"tls": router_tls}
    router_config = _private(directory / "router.json5", json.dumps(router, indent=1) + "\n")
    credentials = {u: _private(directory / f"{u}.json", json.dumps({"user": u, "password": passwords[u]}) + "\n") for u in users}
    observer = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": "observer", "password": passwords["observer"]}}},
    }
    if tls is not None:
        observer["transport"]["link"] = {"tls": tls}
    observer_config = _private(run_dir / "observer.json5", json.dumps(observer, indent=1) + "\n")
    return Security(directory, router_config, credentials, observer_config)


def read_credentials(path: Path) -> tuple[str, str]:
    data = json.loads(Path(path).read_text())
    return data["user"], data["password"]
