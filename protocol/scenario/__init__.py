"""A scenario: the TOML file that every process of a run reads, strictly, into frozen dataclasses.

    model.py    the dataclasses (Scenario, RobotConfig, Faults, ...): what the rest of the code reads
    fields.py   ScenarioError and typed access to raw tables (every error names its field)
    robots.py   one [[robots]] table, with the defaults merged in
    parse.py    the whole file: robots, graph, faults, supervision, placement, obstacles
    plant.py    [plant]: simulated robots, or ROS 2 robots through the bridge
    files.py    load (TOML + `--set` overrides + parse), dumps

docs/scenarios.md is the reference of the format.
"""

from protocol.scenario.fields import ScenarioError
from protocol.scenario.files import apply_override, dumps, load, load_raw, parse_override
from protocol.scenario.model import RobotConfig, Scenario
from protocol.scenario.parse import parse, parse_placement

__all__ = ["RobotConfig", "Scenario", "ScenarioError", "apply_override", "dumps", "load", "load_raw", "parse",
           "parse_override", "parse_placement"]
