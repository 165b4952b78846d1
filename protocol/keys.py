"""Every key expression of a run, in one place.

    fleet/<run>/world/pose/<robot>          world -> all     Pose, once per step
    fleet/<run>/world/clock                 world -> all     Clock: start, every step, done/abort
    fleet/<run>/robot/<robot>/state         robot -> its followers (and observers)   State
    fleet/<run>/robot/<robot>/plan          robot -> its followers   Plan u_hat(.; k+1) (step 2d)
    fleet/<run>/robot/<robot>/cmd           robot -> world   Cmd u(k)
    fleet/<run>/robot/<robot>/telemetry     robot -> observers   Telemetry
    fleet/<run>/alive/<role>/<id>/<instance>   liveliness tokens (role: world, robot, recorder)

`<run>` keeps runs that share a router apart; `<instance>` (random per process) keeps a
duplicate process from masking a dead one.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "fleet"
NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # run ids, robot ids and instance ids: one key chunk
ROBOT_FAMILIES = ("state", "plan", "cmd", "telemetry")
WORLD = "world"


def check_name(name: str, what: str) -> str:
    if not isinstance(name, str) or not NAME.match(name):
        raise ValueError(f"{what} {name!r} must be 1-64 characters of A-Z a-z 0-9 _ -")
    return name


@dataclass(frozen=True)
class Keys:
    run: str

    def __post_init__(self):
        check_name(self.run, "run id")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run}"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    @property
    def clock(self) -> str:
        return f"{self.prefix}/world/clock"

    def pose(self, robot: str) -> str:
        return f"{self.prefix}/world/pose/{robot}"

    @property
    def all_poses(self) -> str:
        return f"{self.prefix}/world/pose/*"

    def robot(self, robot: str, family: str) -> str:
        assert family in ROBOT_FAMILIES, family
        return f"{self.prefix}/robot/{robot}/{family}"

    def all_robots(self, family: str) -> str:
        assert family in ROBOT_FAMILIES, family
        return f"{self.prefix}/robot/*/{family}"

    def alive(self, role: str, ident: str, instance: str) -> str:
        return f"{self.prefix}/alive/{role}/{ident}/{instance}"

    def alive_role(self, role: str) -> str:
        return f"{self.prefix}/alive/{role}/**"

    def parse(self, key: str) -> tuple[str, str] | None:
        """(family, subject) of a data key of this run: ("pose", robot), ("clock", "world"),
        ("state", robot), ...; None for anything else."""
        parts = key.split("/")
        if len(parts) < 4 or parts[0] != ROOT or parts[1] != self.run:
            return None
        rest = parts[2:]
        if rest == ["world", "clock"]:
            return "clock", WORLD
        if len(rest) == 3 and rest[:2] == ["world", "pose"] and NAME.match(rest[2]):
            return "pose", rest[2]
        if len(rest) == 3 and rest[0] == "robot" and rest[2] in ROBOT_FAMILIES and NAME.match(rest[1]):
            return rest[2], rest[1]
        return None

    def parse_alive(self, key: str) -> tuple[str, str, str] | None:
        """(role, id, instance) of a liveliness key of this run, or None."""
        parts = key.split("/")
        if len(parts) != 6 or parts[:3] != [ROOT, self.run, "alive"] or not all(NAME.match(p) for p in parts[3:]):
            return None
        return parts[3], parts[4], parts[5]
