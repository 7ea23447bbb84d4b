"""The paper's reported numbers (ma-icbf-paper.tex, "Evaluation and Discussion": the coordinates of
its figures and its generalization table; collected in the design notes' experiments.md), drawn and
tabulated beside ours: its empty world beside ``empty``, its maze (MA-CBF's layout) beside
``paper_maze``.  ``PAPER[(world, metric)][method]`` maps N to the value; an N it did not report is
absent (the MARL methods up to 32 agents, GCBF up to 256; PIC's first point is at N = 6, not on our
grid, and is left out)."""

from __future__ import annotations

_N = (4, 8, 16, 32, 64, 128, 256, 512, 1024)


def _at(ns, values) -> dict:
    return dict(zip(ns, values))


_MARL_N = _N[:4]  # 4 .. 32
PAPER = {
    ("empty", "collision_avoidance_pct"): {
        "ma-icbf": _at(_N, [100] * 9),
        "macbf": _at(_N, [100, 100, 98.66, 98.03, 96.68, 96, 91, 96, 94]),
        "gcbf": _at(_N, [100, 100, 100, 81.25, 67, 51, 40.75]),
        "informarl": _at(_N, [98, 98, 97, 94]),
        "mappo": _at(_N, [97, 99, 98, 96]),
        "pic": _at(_N[1:], [75, 68, 53]),
    },
    ("paper_maze", "collision_avoidance_pct"): {
        "ma-icbf": _at(_N, [100] * 9),
        "macbf": _at(_N, [100, 100, 100, 100, 100, 97, 97, 96, 94]),
        "gcbf": _at(_N, [100, 75, 62.5, 66, 66, 41, 25.75]),
        "informarl": _at(_N, [38, 69, 50, 59]),
        "mappo": _at(_N, [34, 68, 56, 50]),
        "pic": _at(_N, [75, 62, 56, 40]),
    },
    ("empty", "deadlocks"): {
        "ma-icbf": _at(_N[1:], [0, 3, 3, 8, 16, 9, 20, 22]),
        "macbf": _at(_N[1:], [3, 10, 17, 47, 69, 82, 139, 359]),
        "gcbf": _at(_N[1:], [6, 14, 28, 52, 113, 243]),
        "informarl": _at(_MARL_N, [0] * 4),
        "mappo": _at(_MARL_N, [0] * 4),
        "pic": _at(_N[1:4], [0] * 3),
    },
    ("paper_maze", "deadlocks"): {
        "ma-icbf": _at(_N[1:], [0, 2, 3, 9, 10, 6, 15, 7]),
        "macbf": _at(_N[1:], [2, 5, 21, 39, 72, 97, 113, 84]),
        "gcbf": _at(_N[1:], [3, 16, 26, 52, 99, 201]),
        "informarl": _at(_MARL_N, [0] * 4),
        "mappo": _at(_MARL_N, [0] * 4),
        "pic": _at(_N[1:4], [0] * 3),
    },
    ("empty", "input_violations"): {
        "ma-icbf": _at(_N[1:], [0] * 8),
        "macbf": _at(_N[1:], [2, 7, 21, 49, 102, 214, 457, 948]),
        "gcbf": _at(_N[1:], [0, 1, 5, 9, 17, 25]),
        "informarl": _at(_MARL_N, [4, 8, 16, 32]),
        "mappo": _at(_MARL_N, [4, 8, 16, 32]),
        "pic": _at(_N[1:4], [6, 15, 28]),
    },
    ("paper_maze", "input_violations"): {
        "ma-icbf": _at(_N[1:], [0] * 8),
        "macbf": _at(_N[1:], [4, 13, 27, 60, 123, 246, 494, 1006]),
        "gcbf": _at(_N[1:], [1, 3, 7, 18, 45, 98]),
        "informarl": _at(_MARL_N, [4, 8, 16, 32]),
        "mappo": _at(_MARL_N, [4, 8, 16, 32]),
        "pic": _at(_N[1:4], [7, 15, 30]),
    },
    # computation time per agent; the caption says milliseconds (the axis label says seconds)
    ("empty", "controller_ms_per_agent"): {
        "ma-icbf": _at(_N[1:], [0.040, 0.093, 0.593, 0.750, 0.750, 1.128, 1.968, 3.875]),
        "macbf": _at(_N[1:], [0.027, 0.044, 0.531, 0.700, 0.760, 1.240, 1.953, 3.689]),
        "gcbf": _at(_N[1:], [4.685, 5.125, 6.437, 6.781, 8.703, 10.786]),
        "informarl": _at(_MARL_N, [1.625, 1.780, 1.968, 4.625]),
        "mappo": _at(_MARL_N, [4.250, 4.290, 5.370, 7.000]),
        "pic": _at(_MARL_N, [0.155, 0.100, 0.050, 34.000]),
    },
    ("paper_maze", "controller_ms_per_agent"): {
        "ma-icbf": _at(_N[1:], [0.400, 0.160, 0.660, 0.890, 0.830, 1.380, 2.240, 3.940]),
        "macbf": _at(_N[1:], [0.370, 0.140, 0.560, 0.703, 0.671, 1.015, 1.880, 3.740]),
        "gcbf": _at(_N[1:], [15.375, 21.870, 22.560, 24.310, 62.984, 77.570]),
        "informarl": _at(_MARL_N, [1.940, 2.250, 4.030, 10.830]),
        "mappo": _at(_MARL_N, [2.500, 2.620, 4.540, 10.240]),
        "pic": _at(_N[1:4], [0.080, 0.070, 36.000]),
        # its NN+MPC bar chart (the same figure gives MA-ICBF 0.988, 1.240, 2.100 there)
        "nn+mpc": _at(_N[6:], [1.503, 2.490, 4.140]),
    },
}
PAPER_NOTE = (
    "Rows `paper: X` are the paper's reported averages over its 5 trials, read from its figures' "
    "coordinates (its empty world beside `empty`, its maze, MA-CBF's layout, beside `paper_maze`; "
    "deadlocks counted with the authors' 6-step window, ours with 40 steps, see maicbf_env/metrics.py; "
    "times per agent in the caption's milliseconds, on the authors' machine; `paper: nn+mpc` from its "
    "NN+MPC bar chart); not measured here."
)

# The generalization table (maze, trained with m agents, tested with n): MPC-ICBF triggers, deadlocks.
# Its trigger is the paper's (a collision anticipated by rolling the network forward), counted here
# by safety=paper+backstop cells as `filter_paper_triggers`.
PAPER_GENERALIZATION = {
    4: {256: (21, 6), 512: (73, 15), 1024: (280, 18)},
    8: {256: (0, 0), 512: (1, 0), 1024: (10, 0)},
    16: {256: (0, 0), 512: (0, 0), 1024: (2, 0)},
}

# its MA-ICBF vs NN+MPC bar chart (maze): N -> (MA-ICBF, NN+MPC) computation time per agent
PAPER_TIME_BARS = {256: (0.988, 1.503), 512: (1.240, 2.490), 1024: (2.100, 4.140)}
