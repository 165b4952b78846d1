"""One colour per robot, the same in the recording (world/recording/writer.py) and the figures
(launch/analysis/figures.py): Tableau 10 and its light half, so neighbours in a chain or tree differ."""

from __future__ import annotations

import numpy as np

PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207), (174, 199, 232), (255, 187, 120),
           (152, 223, 138), (255, 152, 150), (197, 176, 213), (196, 156, 148), (247, 182, 210), (219, 219, 141)]


def robot_colours(n: int) -> np.ndarray:
    """(n, 3) uint8: robot i (in the scenario's order) gets PALETTE[i mod len]."""
    return np.array([PALETTE[i % len(PALETTE)] for i in range(n)], dtype=np.uint8)
