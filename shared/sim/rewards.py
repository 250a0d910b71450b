"""The training reward (docs/protocol.md §11), bugs fixed (§14.16 there); shared by the PettingZoo env and the
trainer.

* utility term: observable frontiers of the target node inside the final wedge / (78 / (360 / FoV)), counted on the
  graph before this step's update for every agent alike (the reference's value depends on agent order);
* trajectory term: cos(final heading - move direction), 0 for an agent that did not move (the reference takes
  atan2(0, 0) = 0 as the move direction);
* team term, shared: frontier voxels emptied this step / 39 - 0.5 (counted by voxel, not by representative point),
  plus 10 on the step that reaches the exploration threshold (not one step later).
"""

from __future__ import annotations

import numpy as np

from shared.world.config import WorldConfig
from shared.world.world import StepInfo

SUCCESS_BONUS = 10.0


def step_rewards(info: StepInfo, cfg: WorldConfig, success: bool) -> np.ndarray:
    """(n_agents,) rewards of one step.

    Args:
        info: What the world returned for the step.
        cfg: World settings (FoV and normalisers).
        success: The episode ended successfully with this step.
    """
    r_util = info.facing_frontiers / (cfg.utility_norm / (360.0 / cfg.fov_deg))
    moved = info.moved_m > 0
    r_traj = np.where(moved, np.cos(np.deg2rad(info.headings_deg - np.nan_to_num(info.move_bearing_deg))), 0.0)
    r_team = info.removed_frontier_voxels / cfg.team_reward_norm - 0.5
    if info.done and success:
        r_team += SUCCESS_BONUS
    return (r_util + r_traj + r_team).astype(np.float64)
