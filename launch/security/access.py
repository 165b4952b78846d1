"""Per-run credentials and the router's access control (docs/failures.md).

For each run the launcher makes one Zenoh user per robot (`robot-<id>`), one for the world,
one for the recorder, one for itself and a read-only `observer`, with random passwords, and a
router configuration with user-password authentication and access control, deny by default:

    everyone           may subscribe to the run's keys (data and liveliness) and receive them
    world              may put on fleet/<run>/world/** and declare its own liveliness token
    robot-<j>          may put on fleet/<run>/robot/<j>/** and declare only its own token
    recorder           may declare its own token (so the world can wait for it) and put its report
                       (fleet/<run>/recorder/**: what the recording holds and misses)
    operator           may ask the world for a change (a query on fleet/<run>/operator/**), which
                       the world alone answers (it alone may declare that queryable)
    launcher, observer may only subscribe

Everything is written into <run dir>/security/ with mode 0600: the password dictionary, the
router's configuration, one credentials file per user (JSON: user, password) and
observer.json5, a complete Zenoh client configuration for watching the run live with any
Zenoh tool, and operator.json5, the same for the operator (`fleet ctl RUN_DIR reshape | route`).

Over several hosts (launch/hosts/remote.py) each host H runs its own router, which its pieces join
with their own credentials and which applies the same rules to them (`host_router`); it joins
the launcher's router as `router-<H>`, which may put only what H's pieces may. So whichever
router a process connects through, only robot j's credentials put on robot j's keys, and a
host's credentials never leave it: the launcher's dictionary holds only its own pieces, the
host routers and the host daemons (`host-<H>`, which may use only their control keys).
Zenoh's user-password authentication proves the connecting side only; a host's router knows
its uplink by the launcher's router's Zenoh id (random per run, sent sealed).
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
    passwords: dict[str, str]  # user -> password (what the hosts' routers get of it: host_router)
    zid: str | None = None  # the launcher's router's Zenoh id, over several hosts
    host_passwords: dict | None = None  # host -> its daemon's Zenoh password (from its key)


def write_private(path: Path, text: str) -> Path:
    """Write `text` to `path`, readable by this user only (0600)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)
    return path


HOST_CONTROL = "fleet/_hosts"  # the launcher <-> host daemons channel (protocol/keys.py HostKeys)
_EVERY_MESSAGE = ["put", "delete", "declare_subscriber", "declare_liveliness_subscriber", "liveliness_token",
                  "liveliness_query", "reply", "query", "declare_queryable"]


def rights(run: str, piece: str) -> list[tuple[str, str]]:
    """(message, key) a piece may send: "world", "recorder", a robot id; nothing for the others."""
    prefix = f"fleet/{run}"
    if piece == "world":
        return [("put", f"{prefix}/world/**"), ("liveliness_token", f"{prefix}/alive/world/**"),
                ("declare_queryable", f"{prefix}/operator/**")]
    if piece == "operator":
        return [("query", f"{prefix}/operator/**")]
    if piece == "recorder":
        return [("put", f"{prefix}/recorder/**"), ("liveliness_token", f"{prefix}/alive/recorder/**")]
    if piece in ("launcher", "observer"):
        return []
    return [("put", f"{prefix}/robot/{piece}/**"), ("liveliness_token", f"{prefix}/alive/robot/{piece}/**")]


def access_control(run: str, users: dict[str, list[str]], *, hosts: list[str] = (), uplink_zid: str | None = None) -> dict:
    """One router's access_control section. `users`: user -> the pieces whose rights it has
    (a robot's user its robot; a host's router, `router-<H>`, every piece placed on H); every
    user may subscribe to the run and receive it. `hosts`: the host daemons this router serves
    (the launcher's router: `host-<H>` may use only H's control keys). `uplink_zid`: a host's
    router trusts its link to the launcher's router, known by its Zenoh id."""
    prefix = f"fleet/{run}"
    everything = [f"{prefix}/**"]

    def rule(rule_id, flows, messages, keys):
        return {"id": rule_id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}

    rules = [
        rule("subscribe", ["ingress"], ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "reply"], everything),
        rule("receive", ["egress"], ["put", "delete", "declare_subscriber", "declare_liveliness_subscriber", "liveliness_token",
                                     "liveliness_query", "reply"], everything),
    ]
    names = list(users)
    policies = [{"id": "everyone", "rules": ["subscribe", "receive"], "subjects": names}]
    for user, pieces in users.items():
        granted = [(m, k) for piece in pieces for m, k in rights(run, piece)]
        for n, message in enumerate(sorted({m for m, _ in granted})):
            rules.append(rule(f"{user}-{message}", ["ingress"], [message], sorted({k for m, k in granted if m == message})))
        ids = [f"{user}-{m}" for m in sorted({m for m, _ in granted})]
        if "world" in pieces:  # the operator's queries reach the world
            rules.append(rule(f"{user}-queries", ["egress"], ["query"], [f"{prefix}/operator/**"]))
            ids.append(f"{user}-queries")
        if ids:
            policies.append({"id": user, "rules": ids, "subjects": [user]})
    subjects = [{"id": u, "usernames": [u]} for u in names]
    if hosts:
        control = f"{HOST_CONTROL}/**"
        rules += [rule("launcher-control-in", ["ingress"], ["put", "liveliness_token", "declare_subscriber",
                                                             "declare_liveliness_subscriber", "liveliness_query"], [control]),
                  rule("launcher-control-out", ["egress"], _EVERY_MESSAGE + ["liveliness_token"], [control])]
        if "launcher" in users:
            policies.append({"id": "launcher-control", "rules": ["launcher-control-in", "launcher-control-out"], "subjects": ["launcher"]})
        for host in hosts:
            own = f"{HOST_CONTROL}/{host}"
            rules += [rule(f"host-{host}-in", ["ingress"], ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
                           [f"{own}/request", f"{own}/alive/**", f"{HOST_CONTROL}/launcher/**"]),
                      rule(f"host-{host}-report", ["ingress"], ["put"], [f"{own}/report"]),
                      rule(f"host-{host}-token", ["ingress"], ["liveliness_token"], [f"{own}/alive/**"]),
                      rule(f"host-{host}-out", ["egress"], ["put", "declare_subscriber", "liveliness_token", "reply"],
                           [f"{own}/**", f"{HOST_CONTROL}/launcher/**"])]
            # during a run the daemon's channel goes through its host's router (launch/hosts/daemon.py), so
            # router-<H> has host-<H>'s rights on the launcher's router
            relay = [f"router-{host}"] if f"router-{host}" in users else []
            policies.append({"id": f"host-{host}", "subjects": [f"host-{host}", *relay],
                             "rules": [f"host-{host}-in", f"host-{host}-report", f"host-{host}-token", f"host-{host}-out"]})
            subjects.append({"id": f"host-{host}", "usernames": [f"host-{host}"]})
    if uplink_zid is not None:
        control = [f"{HOST_CONTROL}/{h}/**" for h in hosts] + ([f"{HOST_CONTROL}/launcher/**"] if hosts else [])
        rules.append(rule("uplink", ["ingress", "egress"], _EVERY_MESSAGE + ["liveliness_token"], everything + control))
        subjects.append({"id": "uplink", "zids": [uplink_zid]})
        policies.append({"id": "uplink", "rules": ["uplink"], "subjects": ["uplink"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# Over several hosts: a router notices a silent link after LEASE_MS (keep-alives every
# LEASE_MS / KEEP_ALIVE), so a cut host's robots are declared lost within a second; a host's
# router tries to reach the launcher's again every RECONNECT_MS once the link is back.
LEASE_MS, KEEP_ALIVE, RECONNECT_MS = 500, 4, 250


def link_settings() -> dict:
    return {"link": {"tx": {"lease": LEASE_MS, "keep_alive": KEEP_ALIVE}}}


def make_security(run_dir: Path, run: str, robot_ids: list[str], endpoint: str, tls: dict | None = None,
                  router_tls: dict | None = None, placement: dict[str, list[str]] | None = None,
                  hosts: list[str] = (), host_passwords: dict[str, str] | None = None, zid: str | None = None) -> Security:
    """Credentials and configurations; `tls`/`router_tls`: the client's and the router's
    transport/link/tls sections when the listener is on TLS. Over several hosts, `placement`
    (host -> pieces placed there) keeps the users of pieces placed elsewhere out of this
    router's dictionary (they authenticate at their own host's router, `host_router`), adds a
    `router-<H>` user per host with the rights of H's pieces, and `host-<H>` daemon users whose
    passwords come from the host keys."""
    placement = placement or {}
    elsewhere = {piece for pieces in placement.values() for piece in pieces}
    directory = run_dir / "security"
    directory.mkdir(mode=0o700, exist_ok=True)
    every = ["world", "recorder", "launcher", "observer", "operator", *(f"robot-{r}" for r in robot_ids)]
    passwords = {u: secrets.token_urlsafe(24) for u in [*every, "router", *(f"router-{h}" for h in placement)]}
    local = {u: [_piece(u)] for u in every if _piece(u) not in elsewhere}
    users = {**local, **{f"router-{h}": list(pieces) for h, pieces in placement.items()}}
    dictionary_users = {**{u: passwords[u] for u in users}, **{f"host-{h}": p for h, p in (host_passwords or {}).items()}}
    dictionary = write_private(directory / "passwords.txt", "".join(f"{u}:{p}\n" for u, p in dictionary_users.items()))
    router = {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": "router", "password": passwords["router"], "dictionary_file": str(dictionary.resolve())}},
                      **(link_settings() if placement else {})},
        "access_control": access_control(run, users, hosts=list(hosts)),
    }
    if zid is not None:
        router["id"] = zid
    if router_tls is not None:
        router["transport"].setdefault("link", {})["tls"] = router_tls
    if "world" in elsewhere:  # the world's host's router stamps what the world receives (its clock)
        router["timestamping"] = {"enabled": {"router": False, "peer": False, "client": False}}
    router_config = write_private(directory / "router.json5", json.dumps(router, indent=1) + "\n")
    credentials = {u: write_private(directory / f"{u}.json", json.dumps({"user": u, "password": passwords[u]}) + "\n") for u in every}
    observer = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": "observer", "password": passwords["observer"]}}},
    }
    if tls is not None:
        observer["transport"]["link"] = {"tls": tls}
    observer_config = write_private(run_dir / "observer.json5", json.dumps(observer, indent=1) + "\n")
    operator = json.loads(json.dumps(observer))
    operator["transport"]["auth"]["usrpwd"] = {"user": "operator", "password": passwords["operator"]}
    write_private(run_dir / "operator.json5", json.dumps(operator, indent=1) + "\n")
    return Security(directory, router_config, credentials, observer_config, passwords, zid, dict(host_passwords or {}))


def _piece(user: str) -> str:
    return user.removeprefix("robot-")


def host_router(security: Security, run: str, host: str, pieces: list[str], uplink: str, *, tls: dict | None = None,
                stamps: bool = False) -> tuple[dict, dict[str, str]]:
    """Host H's router: its configuration (with "{dir}" where H's daemon puts the files, and
    "{listen}" for the loopback endpoint it picks) and the files it needs: the dictionary of H's
    pieces and their credentials. It authenticates to the launcher's router as router-<H>,
    trusts that link (by the launcher's router's Zenoh id) and applies the same per-piece
    rules to its own clients. `stamps`: H runs the world, so H's router stamps arrivals."""
    users = {("robot-" + p if p not in ("world", "recorder") else p): [p] for p in pieces}
    files = {"passwords.txt": "".join(f"{u}:{security.passwords[u]}\n" for u in users)
             + f"host-{host}:{security.host_passwords[host]}\n"}  # its daemon's channel, during the run
    files.update({f"{u}.json": json.dumps({"user": u, "password": security.passwords[u]}) + "\n" for u in users})
    config = {
        "mode": "router",
        "listen": {"endpoints": ["{listen}"]},
        "connect": {"endpoints": [uplink], "timeout_ms": -1, "exit_on_failure": False,
                    "retry": {"period_init_ms": RECONNECT_MS, "period_max_ms": RECONNECT_MS, "period_increase_factor": 1}},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": f"router-{host}", "password": security.passwords[f"router-{host}"],
                                          "dictionary_file": "{dir}/passwords.txt"}}, **link_settings()},
        "access_control": access_control(run, users, hosts=[host], uplink_zid=security.zid),
    }
    if tls is not None:
        config["transport"]["link"]["tls"] = tls
    if not stamps:
        config["timestamping"] = {"enabled": {"router": False, "peer": False, "client": False}}
    return config, files


def read_credentials(path: Path) -> tuple[str, str]:
    data = json.loads(Path(path).read_text())
    return data["user"], data["password"]
