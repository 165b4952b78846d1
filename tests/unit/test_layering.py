"""The layering of docs/architecture.md, read from the source: no module imports from a layer drawn
above its own, and zenoh, rerun, matplotlib and ROS 2 (rclpy, its messages) are imported only where
the design card puts them.
Every import counts, also one inside a function (a lazy import is still a dependency)."""

from __future__ import annotations

import ast

from tests.support import ROOT

PACKAGES = ("agents", "world", "protocol", "launch", "bench")

# Bottom first. A module belongs to the layer of its longest matching prefix and may import
# modules of its own layer and of the layers below.
LAYERS = (
    ("model", ("world", "world.model", "world.buffered")),  # the unicycle (1), written once; compiled CasADi calls
    ("controllers", ("agents",)),  # pure control code and its parameters
    ("contract", ("protocol",)),  # keys, messages, the bus, process lifecycle, the scenario
    ("pieces", ("agents.factory", "agents.process", "world.process", "world.repair", "world.recording", "world.ros2")),  # what a process runs
    ("launch", ("launch", "bench")),  # the `fleet` command: orchestration, hosts, security, analysis
)

# Third-party libraries kept to their corners (a module, or a package prefix).
CONFINED = {
    "zenoh": ("protocol.bus", "agents.process", "world.process", "launch.hosts.daemon", "launch.hosts.remote",
              "bench.profile_fleet"),
    "rerun": ("world.recording.writer", "world.recording.blueprint", "bench.rerun_file_memory"),  # (the last: a reproduction with rerun alone)
    "matplotlib": ("launch.analysis", "bench"),
    **{ros: ("world.ros2",) for ros in ("rclpy", "geometry_msgs", "nav_msgs", "visualization_msgs", "std_msgs", "builtin_interfaces")},
}


def _layer(module: str) -> int | None:
    best: tuple[int, int] | None = None
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and (best is None or len(prefix) > best[1]):
                best = (index, len(prefix))
    return None if best is None else best[0]


def _within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def _imports() -> dict[str, list[tuple[int, str]]]:
    """module -> [(line, imported module), ...] for every module of the project's packages."""
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            module = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            found = []
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    found += [(node.lineno, alias.name) for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    found.append((node.lineno, node.module))
            out[module] = found
    return out


def test_every_module_has_a_layer():
    assert [m for m in _imports() if _layer(m) is None] == []


def _upward(graph: dict[str, list[tuple[int, str]]]) -> list[str]:
    upward = []
    for module, imports in graph.items():
        for line, imported in imports:
            theirs = _layer(imported)
            if theirs is not None and theirs > _layer(module):
                upward.append(f"{module}:{line} ({LAYERS[_layer(module)][0]}) imports {imported} ({LAYERS[theirs][0]})")
    return upward


def _strays(graph: dict[str, list[tuple[int, str]]]) -> list[str]:
    return [f"{module}:{line} imports {imported}" for module, imports in graph.items() for line, imported in imports
            for library, allowed in CONFINED.items() if _within(imported, (library,)) and not _within(module, allowed)]


def test_no_module_imports_from_a_layer_above_its_own():
    assert _upward(_imports()) == []


def test_zenoh_rerun_and_matplotlib_stay_in_their_corners():
    assert _strays(_imports()) == []


def test_the_controllers_and_the_scenario_reach_no_zenoh_or_rerun_through_any_import():
    graph = _imports()
    for start in [m for m in graph if _layer(m) <= 2 and m != "protocol.bus"] + ["agents.factory"]:
        seen, todo = set(), [start]
        while todo:
            module = todo.pop()
            for _, imported in graph.get(module, ()):
                assert not _within(imported, ("zenoh", "rerun")), f"{start} reaches {imported} through {module}"
                if imported in graph and imported not in seen:
                    seen.add(imported)
                    todo.append(imported)


def test_the_checks_see_what_they_are_for():
    """The imports this project had before its layering, each caught."""
    before = {"agents.process": [(1, "launch.scenario")], "world.recording.writer": [(2, "launch.scenario")],
              "agents.mpc": [(3, "protocol.scenario"), (4, "world.model")], "agents.sbc": [(5, "zenoh")],
              "world.process": [(6, "rerun")], "protocol.scenario": [(7, "agents.mpc")]}
    assert _upward(before) == ["agents.process:1 (pieces) imports launch.scenario (launch)",
                               "world.recording.writer:2 (pieces) imports launch.scenario (launch)",
                               "agents.mpc:3 (controllers) imports protocol.scenario (contract)"]
    assert _strays(before) == ["agents.sbc:5 imports zenoh", "world.process:6 imports rerun"]
