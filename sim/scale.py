"""Large fleets for ``skyherd bench scale``: N robots at the density of issue 16's 1000-robot case.

1000 robots start at random over 120 x 60 m (1.5 m apart at least) and go to a 32 x 32 grid at
2 m pitch (the first 1000 points), seen by one 4K camera (3840 x 2160, fx = fy = 1750) from
60 m, which sees 132 x 74 m. Other N keep the density and the shape: the start box and the
camera height grow with sqrt(N / 1000). The paper-scale robot (safety radius 0.8 m, 1 m/s).
Loads anywhere a scenario is asked for as ``scale:N`` (``skyherd simulate scale:1000``).

Pure: returns a validated :class:`~skyherd.sim.scenario.Scenario`.
"""

from __future__ import annotations

import math

import numpy as np

from .scenario import Scenario, from_dict

SIZES: tuple[int, ...] = (100, 300, 1000, 3000)


def scale_scenario(n: int, duration_s: float = 60.0, seed: int = 0) -> Scenario:
    """The N-robot scenario described in the module doc."""
    if n < 2:
        raise ValueError(f"a formation needs at least 2 robots, got {n}")
    k = math.sqrt(n / 1000.0)
    side = math.ceil(math.sqrt(n))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * 2.0
    grid = grid - grid.mean(axis=0)
    height = 60.0 * k
    return from_dict({
        "name": f"scale{n}", "description": f"{n} robots from random starts to a grid (bench scale)",
        "duration_s": duration_s, "seed": seed,
        "camera": {"height_m": height, "width_px": 3840, "height_px": 2160, "fx": 1750.0, "fy": 1750.0},
        "robots": {"random": {"count": n, "center": [0.0, 0.0], "size_m": [120.0 * k, 60.0 * k],
                              "min_separation_m": 1.5}},
        "target": {"world_points": grid.tolist(), "camera": {"x": 0.0, "y": 0.0, "height_m": height}},
        "vision": {"dictionary": "DICT_4X4_1000" if n <= 1000 else "none"},
    }, f"scale:{n}")
