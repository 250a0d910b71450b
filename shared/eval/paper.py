"""Published results of the MARVEL paper (docs/protocol.md §13.2), kept next to every report.

Values are (mean, std) in metres for lengths, a ratio for overlap and a percentage for success.
"""

from __future__ import annotations

PAPER_PLANNERS = ("Nearest", "MMPF", "NBVP", "Learnt-Greedy", "MARVEL")

TABLE1: dict[int, dict[str, dict[str, tuple[float, float] | float]]] = {
    2: {
        "Nearest": {"length": (637.84, 103.85), "dist90": (529.49, 96.97), "overlap": (0.684, 0.097), "success": 98},
        "MMPF": {"length": (597.91, 123.12), "dist90": (536.73, 115.03), "overlap": (0.023, 0.101), "success": 45},
        "NBVP": {"length": (533.94, 91.63), "dist90": (440.95, 88.20), "overlap": (0.113, 0.212), "success": 82},
        "Learnt-Greedy": {"length": (665.36, 134.11), "dist90": (447.32, 106.44), "overlap": (0.081, 0.183),
                          "success": 73},
        "MARVEL": {"length": (505.25, 89.03), "dist90": (416.44, 84.62), "overlap": (0.048, 0.137), "success": 100},
    },
    4: {
        "Nearest": {"length": (417.92, 89.76), "dist90": (346.50, 80.11), "overlap": (0.693, 0.096), "success": 99},
        "MMPF": {"length": (427.30, 86.46), "dist90": (358.56, 83.64), "overlap": (0.075, 0.143), "success": 95},
        "NBVP": {"length": (416.50, 80.35), "dist90": (329.75, 81.73), "overlap": (0.246, 0.214), "success": 100},
        "Learnt-Greedy": {"length": (433.03, 96.89), "dist90": (318.46, 95.15), "overlap": (0.191, 0.187),
                          "success": 92},
        "MARVEL": {"length": (357.5, 67.07), "dist90": (294.21, 62.45), "overlap": (0.170, 0.169), "success": 100},
    },
    8: {
        "Nearest": {"length": (319.57, 73.66), "dist90": (266.04, 69.99), "overlap": (0.671, 0.109), "success": 99},
        "MMPF": {"length": (311.21, 74.89), "dist90": (279.76, 65.51), "overlap": (0.172, 0.198), "success": 100},
        "NBVP": {"length": (318.99, 59.40), "dist90": (252.08, 56.19), "overlap": (0.401, 0.199), "success": 98},
        "Learnt-Greedy": {"length": (333.73, 109.30), "dist90": (256.40, 67.84), "overlap": (0.306, 0.177),
                          "success": 98},
        "MARVEL": {"length": (279.35, 50.63), "dist90": (231.54, 46.40), "overlap": (0.316, 0.174), "success": 100},
    },
}
"""Table 1: 100 unseen maps, FoV 120 deg, range 10 m, by team size."""

REFERENCE_WORLD_NEAREST_3801_3820 = {"length": (448.4, 64.1), "success": 95}
"""The reference world driven by a nearest-frontier rule on val maps 3801-3820, 4 agents (docs/protocol.md §13.2)."""

PLANNER_TO_PAPER = {"nearest": "Nearest", "mmpf": "MMPF", "nbvp": "NBVP", "learnt-greedy": "Learnt-Greedy",
                    "marvel": "MARVEL"}

TABLE2: dict[float, dict[str, dict[str, tuple[float, float] | float]]] = {
    90.0: {
        "Nearest": {"length": (414.64, 82.28), "dist90": (347.46, 84.07), "overlap": (0.594, 0.125), "success": 97},
        "MMPF": {"length": (472.92, 87.65), "dist90": (388.45, 80.47), "overlap": (0.059, 0.130), "success": 90},
        "NBVP": {"length": (455.28, 82.03), "dist90": (362.53, 85.70), "overlap": (0.203, 0.199), "success": 98},
        "Learnt-Greedy": {"length": (511.77, 103.13), "dist90": (366.97, 102.75), "overlap": (0.180, 0.181),
                          "success": 94},
        "MARVEL": {"length": (378.99, 57.61), "dist90": (313.67, 54.57), "overlap": (0.147, 0.155), "success": 100},
    },
    180.0: {
        "Nearest": {"length": (422.80, 108.04), "dist90": (348.05, 95.57), "overlap": (0.807, 0.124), "success": 99},
        "MMPF": {"length": (389.08, 89.53), "dist90": (320.36, 70.86), "overlap": (0.098, 0.175), "success": 96},
        "NBVP": {"length": (380.55, 84.31), "dist90": (320.88, 83.17), "overlap": (0.321, 0.228), "success": 99},
        "Learnt-Greedy": {"length": (424.74, 105.14), "dist90": (315.65, 83.23), "overlap": (0.216, 0.189),
                          "success": 97},
        "MARVEL": {"length": (328.36, 61.31), "dist90": (273.18, 59.95), "overlap": (0.207, 0.183), "success": 100},
    },
}
"""Table 2: field of view, 4 agents, range 10 m."""

TABLE3: dict[float, dict[str, dict[str, tuple[float, float] | float]]] = {
    12.0: {"MARVEL": {"length": (299.57, 60.33), "dist90": (247.93, 58.7), "overlap": (0.223, 0.188)}},
    15.0: {"MARVEL": {"length": (258.35, 54.96), "dist90": (212.85, 49.5), "overlap": (0.208, 0.190)}},
}
"""Table 3: sensor range, MARVEL only, 4 agents, FoV 120 deg (trained at 10 m)."""


def paper_value(n_agents: int, fov_deg: float, range_m: float, planner: str, key: str
                ) -> tuple[float, float] | float | None:
    """The paper's value of a metric for one of our planners and a setting, or None if the paper has none."""
    name = PLANNER_TO_PAPER.get(planner.split(":", maxsplit=1)[0])
    if name is None:
        return None
    if fov_deg == 120.0 and range_m == 10.0 and n_agents in TABLE1:
        return TABLE1[n_agents].get(name, {}).get(key)
    if n_agents == 4 and range_m == 10.0 and fov_deg in TABLE2:
        return TABLE2[fov_deg].get(name, {}).get(key)
    if n_agents == 4 and fov_deg == 120.0 and range_m in TABLE3:
        return TABLE3[range_m].get(name, {}).get(key)
    return None
