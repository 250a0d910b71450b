"""What a planner sees and what it answers: one agent's view of the shared world in, one viewpoint (node + heading)
out. The world builds views and applies decisions; planners (`shared.planning`, `shared.policy`) consume them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from shared.world.belief import Belief
    from shared.world.config import WorldConfig
    from shared.world.frontiers import FrontierSet
    from shared.world.graph import ViewpointGraph
    from shared.world.maps import GridMap


@dataclass(frozen=True)
class Decision:
    """A viewpoint: where to fly next and which way to face on arrival.

    Attributes:
        target_node: Graph node to fly to; must be a graph neighbour of the agent's node.
        heading_deg: Desired heading on arrival [deg; 0 = +x, 90 = +y]; the world clips it to the yaw limit.
        goal_node: The longer-term goal this move heads for (teammates see it in `claims`), if any.
    """

    target_node: int
    heading_deg: float
    goal_node: int | None = None


@dataclass
class AgentView:
    """What one agent knows when it decides. Arrays and objects are shared; planners must not modify them.

    Attributes:
        agent_id: Index of the deciding agent.
        node: Its current graph node.
        heading_deg: Its current heading [deg].
        team_nodes: (n_agents,) current node of every agent.
        team_headings_deg: (n_agents,) current heading of every agent [deg].
        claims: Decisions teammates have already taken (lockstep) or announced (asynchronous), by agent id.
        dist_m: (n_nodes,) graph distance from `node` to every node [m]; inf if unreachable.
        pred: (n_nodes,) predecessor of every node on its shortest path from `node` (-9999 = none).
        graph: The shared viewpoint graph.
        belief: The shared belief grid.
        frontiers: Current frontier set.
        cfg: World settings (sensor, yaw limit).
        step: Decision step number (0 = first decision).
        team_lengths_m: (n_agents,) path flown so far by every agent [m].
        oracle_map: The ground truth, given only to planners that declare `needs_ground_truth`.
        claimed_cells: Padded flat indices of unknown cells that teammates already on their way are expected to
            reveal (asynchronous mode; in lockstep planners derive this from `claims` themselves), or None.
    """

    agent_id: int
    node: int
    heading_deg: float
    team_nodes: np.ndarray
    team_headings_deg: np.ndarray
    claims: dict[int, Decision]
    dist_m: np.ndarray
    pred: np.ndarray
    graph: ViewpointGraph
    belief: Belief
    frontiers: FrontierSet
    cfg: WorldConfig
    step: int
    team_lengths_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    oracle_map: GridMap | None = None
    claimed_cells: np.ndarray | None = None

    @property
    def n_agents(self) -> int:
        """Team size."""
        return len(self.team_nodes)
