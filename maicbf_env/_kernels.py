"""Compiled (numba) kernels for the env's step: the observation assembly, the neighbour and wall
picks, the maze routes; one import for all of them, and the switch.

The numpy code in ``swarm.py`` / ``worlds.py`` stays the reference (and runs where numba is missing
or ``MAICBF_KERNELS=numpy``); the kernels write the same values bit for bit (each entry is the same
float64 expression rounded once, absent entries the same signed zeros), which
tests/test_env_kernels.py checks.  Serial, on the calling thread, cached on disk, compiled on first
use (``_kernels_jit``).  By what they work on:

* ``_kernels_agents``: the observation, the agents' neighbour picks and Verlet lists, the nearest agent;
* ``_kernels_walls``: the wall picks, the wall lists' rebuild, the nearest walls from a cell table;
* ``_kernels_routes``: the waypoint cache and legs, the next cell on the maze tree.

Callers test ``enabled()`` on this module (tests switch it with monkeypatch).
"""

from __future__ import annotations

import os

from ._kernels_agents import assemble_obs, nearest_other, neighbour_picks, verlet_lists
from ._kernels_jit import AVAILABLE
from ._kernels_routes import next_cell_kernel, waypoint_legs_kernel, waypoint_moved_kernel, waypoint_plan_kernel
from ._kernels_walls import grid_walls, relist, relist_write, wall_picks

__all__ = [
    "available",
    "enabled",
    "assemble_obs",
    "neighbour_picks",
    "verlet_lists",
    "nearest_other",
    "wall_picks",
    "relist",
    "relist_write",
    "grid_walls",
    "waypoint_moved_kernel",
    "waypoint_legs_kernel",
    "waypoint_plan_kernel",
    "next_cell_kernel",
]


def available() -> bool:
    return AVAILABLE


def enabled() -> bool:
    return AVAILABLE and os.environ.get("MAICBF_KERNELS", "").strip().lower() != "numpy"


# the names worlds.py and scene_worlds.py call (the public ones above are the same functions)
_waypoint_moved_kernel = waypoint_moved_kernel
_waypoint_legs_kernel = waypoint_legs_kernel
_waypoint_plan_kernel = waypoint_plan_kernel
_next_cell_kernel = next_cell_kernel
