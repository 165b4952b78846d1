"""One colour per robot, the same in the recording (world/recording/writer.py) and the figures
(launch/analysis/figures.py).

Up to DISTINCT robots each has a colour of its own (Tableau 10 and its light half, so neighbours
in a chain or tree differ). Beyond, 18 colours would cycle and each stand for several robots, so
the colour says where a robot sits instead: a continuous colormap by depth in its formation (the
root darkest), matplotlib's "plasma" from 0 to 0.88 (its last, lightest part does not show on a
white background), sampled at nine points and interpolated.
"""

from __future__ import annotations

import numpy as np

from protocol.scenario import Scenario

PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207), (174, 199, 232), (255, 187, 120),
           (152, 223, 138), (255, 152, 150), (197, 176, 213), (196, 156, 148), (247, 182, 210), (219, 219, 141)]
DISTINCT = 12  # robots: up to this many, one palette colour each (and every label and legend entry shown)
PLASMA = np.array([(13, 8, 135), (70, 3, 159), (114, 1, 168), (154, 22, 159), (188, 53, 135), (214, 85, 109),
                   (235, 118, 85), (250, 156, 60), (253, 198, 39)], dtype=np.float64)  # plasma(0 .. 0.88)


def by_depth(fraction: np.ndarray) -> np.ndarray:
    """(n, 3) uint8: the colormap at each fraction in [0, 1]."""
    x = np.clip(np.asarray(fraction, dtype=np.float64), 0.0, 1.0) * (len(PLASMA) - 1)
    low = np.minimum(np.floor(x).astype(int), len(PLASMA) - 2)
    mix = (x - low)[:, None]
    return np.round(PLASMA[low] * (1 - mix) + PLASMA[low + 1] * mix).astype(np.uint8)


def robot_colours(scenario: Scenario) -> np.ndarray:
    """(N, 3) uint8, scenario order: PALETTE[i] for up to DISTINCT robots, else by depth."""
    n = len(scenario.robots)
    if n <= DISTINCT:
        return np.array([PALETTE[i % len(PALETTE)] for i in range(n)], dtype=np.uint8)
    d = np.array([scenario.depth(r.id) for r in scenario.robots])
    return by_depth(d / max(1, d.max()))
