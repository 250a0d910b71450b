"""`predictive`: explorer's set cover and min-max tours on views scored by what they would reveal of a predicted map.

Every team plan (once per step) the planner asks a map predictor for P(free) of every cell of the belief
(`shared.policy.predictor.MapPredictor`: known cells 1 / 0, unknown cells a probability) and scores every candidate
view (node x heading bin) by the expected number of free cells it would newly reveal:

    info(view) = sum over unknown cells c in the wedge of  value(P(c free)) x P(c visible),
    P(c visible) = product of P(free) of the cells before c on the ray from the node,

with `value(p) = p x (1 - confidence_weight x H(p))` (H: binary entropy in bits; 0 trusts every prediction alike).
The ray walk is vectorised over every candidate node and `ray_step_deg`-spaced rays; a ray sample stands for the
area of its annulus sector, so `info` is in cells. The frontier points the views cover are explorer's; the greedy
cover takes the view with the highest `newly covered share x (count_weight x points + info_weight x info)` and never
a view whose remaining predicted information is below `min_info_cells`: frontiers predicted to lead nowhere stop
attracting drones, views into large predicted rooms come first. When no view is left that way but frontiers remain,
the plain frontier cover (explorer's) takes over, so the episode completes like explorer's; with fewer views than
agents, explorer's views of the points left keep the other agents busy (`fill_team`).

Predictors: `prior` (every unknown cell free with probability `p_free`: the ablation, no learning), `learned`
(`weights`, a file written by the predictor trainer) and `truth` (the ground truth, lockstep benchmark only: the
upper bound of what a prediction can give).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from shared.errors import SwarmError
from shared.planning.explorer import ExplorerPlanner, ExplorerSettings
from shared.planning.gain import MoveGain
from shared.planning.viewpoints import Viewpoint, greedy_cover
from shared.policy.settings import WEIGHTS_DIR
from shared.world.cells import FREE, UNKNOWN
from shared.world.config import WorldConfig
from shared.world.headings import BIN_CENTRES_DEG, in_wedge

if TYPE_CHECKING:
    from shared.world.belief import Belief
    from shared.world.view import AgentView

PREDICTORS = ("prior", "learned", "truth")
DEFAULT_WEIGHTS = "policy_weights/predictor/predictor.pt"
"""Relative paths are looked up from the working directory, then from the repository root."""


@dataclass(frozen=True)
class PredictiveSettings(ExplorerSettings):
    """Tuning of the predictive planner (explorer's settings plus the prediction and the view score)."""

    predictor: str = "learned"
    """Where P(free) of unknown cells comes from: learned (the trained map predictor, `weights`) | prior (every
    unknown cell `p_free`: the ablation) | truth (the ground truth, lockstep only)."""
    p_free: float = 0.5
    """The prior predictor's P(free) of every unknown cell."""
    weights: str = DEFAULT_WEIGHTS
    """The learned predictor's weights file."""
    info_weight: float = 1.0
    """Weight of a view's predicted information [per cell] in the cover score."""
    count_weight: float = 0.0
    """Weight of a view's frontier points in the cover score (explorer's score alone: info_weight 0)."""
    min_info_cells: float = 32.0
    """A view whose remaining predicted information is below this many cells is not chosen."""
    confidence_weight: float = 0.0
    """How much an uncertain prediction counts less: value(p) = p (1 - confidence_weight H(p)), in [0, 1]."""
    ray_step_deg: float = 5.0
    """Angular spacing of the rays of the information walk [deg]."""
    fill_team: bool = True
    """With fewer informative views than agents, add explorer's views of the frontier points left, one per
    agent without a view (else those agents stand by)."""
    heading_min_p: float = 0.0
    """Heading choice: a cell counts as what a move could reveal when P(visible) x P(free) reaches this; 0 keeps
    explorer's optimistic count (every unknown cell before a known obstacle)."""

    def __post_init__(self) -> None:
        if self.predictor not in PREDICTORS:
            raise ValueError(f"predictor must be one of {', '.join(PREDICTORS)} (got {self.predictor!r})")
        if not 0.0 <= self.p_free <= 1.0:
            raise ValueError(f"p_free must be in [0, 1] (got {self.p_free})")
        if not 0.0 <= self.confidence_weight <= 1.0:
            raise ValueError(f"confidence_weight must be in [0, 1] (got {self.confidence_weight})")
        if not 0.0 <= self.heading_min_p <= 1.0:
            raise ValueError(f"heading_min_p must be in [0, 1] (got {self.heading_min_p})")
        if not 0.0 < self.ray_step_deg <= 45.0:
            raise ValueError(f"ray_step_deg must be in (0, 45] (got {self.ray_step_deg})")
        if self.info_weight < 0 or self.count_weight < 0 or self.info_weight + self.count_weight <= 0:
            raise ValueError("info_weight and count_weight must be >= 0, not both 0")

    @property
    def needs_ground_truth(self) -> bool:
        """True for the `truth` predictor: such a planner runs only in the lockstep benchmark."""
        return self.predictor == "truth"

    def weights_path(self) -> Path:
        """The learned predictor's weights file: `weights` as given, or under the repository root if relative and
        absent from the working directory."""
        p = Path(self.weights)
        if p.is_absolute() or p.is_file():
            return p
        return WEIGHTS_DIR.parent / p


class RayFan:
    """Rays of one range at evenly spaced angles, as flat offsets into a belief's padded grid (built once).

    Args:
        belief: The belief whose ray table and padded width the rays use.
        range_cells: Sensor range [cells].
        step_deg: Angular spacing of the rays [deg].
    """

    def __init__(self, belief: Belief, range_cells: float, step_deg: float) -> None:
        t = belief.table
        self.angles_deg = np.arange(0.0, 360.0, step_deg)
        rad = np.deg2rad(self.angles_deg)
        dx = np.round(range_cells * np.cos(rad)).astype(np.int64)
        dy = np.round(range_cells * np.sin(rad)).astype(np.int64)
        ids = t.walk_ids(dx, dy)
        self.lengths = t.lengths[ids]
        n = int(self.lengths.max()) + 1
        self.offsets = t.offsets[ids, :n]
        steps = t.steps[:n][None, :]
        inside = steps < self.lengths[:, None]
        # a 4-connected walk of L cells spans the Euclidean range: step k lies at k / L of it
        radius = steps * (range_cells / np.maximum(self.lengths[:, None], 1))
        area = np.where(inside & (steps > 0), np.maximum(radius, 0.5) * np.deg2rad(step_deg), 0.0)
        self.area_cells = area.astype(np.float32)
        """(rays, steps): the cells a sample stands for (its annulus sector), 0 past the ray's end."""


def cell_values(p_free: np.ndarray, confidence_weight: float) -> np.ndarray:
    """Worth of revealing a cell of predicted P(free) `p_free`: p (1 - confidence_weight x H(p)) [free cells]."""
    if confidence_weight == 0.0:
        return p_free
    p = np.clip(p_free, 1e-6, 1.0 - 1e-6)
    entropy_bits = -(p * np.log2(p) + (1.0 - p) * np.log2(1.0 - p))
    return np.asarray(p_free * (1.0 - confidence_weight * entropy_bits))


def ray_information(fan: RayFan, belief_flat: np.ndarray, p_free_flat: np.ndarray, origins_flat: np.ndarray,
                    confidence_weight: float = 0.0) -> np.ndarray:
    """Expected free cells each ray from each origin would newly reveal of the predicted map.

    Args:
        fan: The rays.
        belief_flat: Padded belief, flattened (cell codes).
        p_free_flat: Padded P(free), flattened (known free 1, occupied and outside 0).
        origins_flat: (N,) padded flat indices of the sensor cells.
        confidence_weight: See `cell_values`.

    Returns:
        (N, rays) expected revealed free cells [cells].
    """
    idx = fan.offsets[None, :, :] + origins_flat[:, None, None]
    p = p_free_flat[idx]
    # visible: every cell before it on the ray is free (the cell itself may be the obstacle that stops the ray)
    before = np.cumprod(p, axis=2)
    visible = np.concatenate((np.ones_like(before[:, :, :1]), before[:, :, :-1]), axis=2)
    unknown = belief_flat[idx] == UNKNOWN
    gain = np.where(unknown, cell_values(p, confidence_weight), 0.0) * visible
    return np.asarray((gain * fan.area_cells[None]).sum(axis=2))


def likely_visible(fan: RayFan, belief_flat: np.ndarray, p_free_flat: np.ndarray, origin_flat: int,
                   min_p: float) -> np.ndarray:
    """Sorted distinct padded flat indices of the unknown cells seen from `origin_flat` (any heading) with
    P(visible) x P(free) >= `min_p` on the predicted map."""
    idx = fan.offsets + origin_flat
    p = p_free_flat[idx]
    before = np.cumprod(p, axis=1)
    visible = np.concatenate((np.ones_like(before[:, :1]), before[:, :-1]), axis=1)
    keep = (belief_flat[idx] == UNKNOWN) & (fan.area_cells > 0) & (visible * p >= min_p)
    return np.unique(idx[keep])


def view_information(fan: RayFan, ray_info: np.ndarray, fov_deg: float) -> np.ndarray:
    """(N, 36) expected revealed free cells of a sensor facing each heading bin centre, from per-ray values."""
    wedge = in_wedge(fan.angles_deg[None, :], BIN_CENTRES_DEG[:, None], fov_deg)
    return np.asarray(ray_info @ wedge.T.astype(np.float64))


def padded_p_free(belief: Belief, p_free: np.ndarray) -> np.ndarray:
    """P(free) on the belief's padded grid, flattened: the interior from `p_free` (H, W), the border 0."""
    out = np.zeros(belief.belief_pad.shape, dtype=np.float32)
    p = belief.pad
    out[p : p + belief.height, p : p + belief.width] = p_free
    return out.ravel()


def weighted_cover(rows: np.ndarray, cover: np.ndarray, info_cells: np.ndarray, settings: PredictiveSettings
                   ) -> list[Viewpoint]:
    """Greedy cover of the frontier points by views scored by their share of still-uncovered points times
    `count_weight x points + info_weight x info`; views under `min_info_cells` of remaining information are skipped.

    Args:
        rows: (R, 2) (node, bin) of the candidate views.
        cover: (R, F) bool frontier points each view sees.
        info_cells: (R,) predicted information of each view [cells].
        settings: The weights and thresholds.
    """
    if cover.shape[0] == 0:
        return []
    total = cover.sum(axis=1).astype(np.float64)
    left = total.copy()
    worth = settings.count_weight * total + settings.info_weight * info_cells
    uncovered = np.ones(cover.shape[1], dtype=bool)
    out: list[Viewpoint] = []
    while len(out) < settings.max_views:
        share = left / np.maximum(total, 1.0)
        eligible = (left >= settings.min_gain) & (share * info_cells >= settings.min_info_cells)
        if not eligible.any():
            break
        r = int(np.argmax(np.where(eligible, share * worth, -np.inf)))
        newly = cover[r] & uncovered
        out.append(Viewpoint(node=int(rows[r, 0]), bin=int(rows[r, 1]), covered=np.flatnonzero(newly)))
        uncovered &= ~newly
        left -= cover[:, newly].sum(axis=1)
    return out


def make_predictor(settings: PredictiveSettings) -> Any:
    """The `MapPredictor` of the settings (None for `truth`, which reads the view's ground truth).

    Raises:
        SwarmError: the learned predictor's weights file is missing.
    """
    if settings.predictor == "truth":
        return None
    from shared.policy.predictor import PriorMeanPredictor, load_predictor

    if settings.predictor == "prior":
        return PriorMeanPredictor(settings.p_free)
    return load_predictor(settings.weights_path())


class PredictivePlanner(ExplorerPlanner):
    """Explorer on views scored by the expected information of a predicted map."""

    name = "predictive"

    def __init__(self, settings: PredictiveSettings | None = None) -> None:
        self.pset = settings or PredictiveSettings()
        super().__init__(self.pset)
        self.needs_ground_truth = self.pset.needs_ground_truth
        if self.pset.predictor == "learned" and not self.pset.weights_path().is_file():
            raise SwarmError(f"predictive: no predictor weights file {self.pset.weights_path()} "
                             "(train it with python -m services.trainer.predictor_train, or set weights=PATH)")
        self._predictor: Any = make_predictor(self.pset)
        """Made here, not at the first decision: the predictor module imports torch (seconds)."""
        self._fan: RayFan | None = None
        self._fine_fan: RayFan | None = None
        self._p_key: tuple[int, int, int] | None = None
        self._p_pad = np.zeros(0)
        self.last_info: np.ndarray | None = None
        """The last plan's (rows,) predicted information per candidate view [cells] (for tests and plots)."""

    def reset(self, n_agents: int, cfg: WorldConfig, seed: int) -> None:
        """Forget the episode; the ray fan is rebuilt for the next belief."""
        super().reset(n_agents, cfg, seed)
        self._fan = None
        self._fine_fan = None
        self._p_key = None

    def predicted_p_free(self, view: AgentView) -> np.ndarray:
        """(H, W) P(free) of every cell of the view's belief.

        Raises:
            SwarmError: `truth` without a ground truth in the view (service mode).
        """
        belief = view.belief.belief
        if self.pset.predictor == "truth":
            if view.oracle_map is None:
                raise SwarmError("predictive:predictor=truth needs the ground truth, which only the lockstep "
                                 "benchmark gives; use predictor=prior or predictor=learned")
            return np.where(belief == UNKNOWN, view.oracle_map.gt == FREE, belief == FREE).astype(np.float32)
        return np.asarray(self._predictor.predict_cells(belief))

    def _predicted_pad(self, view: AgentView) -> np.ndarray:
        """The padded flat P(free) of the view's belief, predicted once per step."""
        key = (id(view.belief), view.graph.version, view.step)
        if self._p_key != key:
            self._p_pad = padded_p_free(view.belief, self.predicted_p_free(view))
            self._p_key = key
        return self._p_pad

    def view_scores(self, view: AgentView, nodes: np.ndarray) -> np.ndarray:
        """(len(nodes), 36) predicted information of every heading bin at each node [cells]."""
        b, cfg = view.belief, view.cfg
        if self._fan is None or self._fan.offsets.shape[1] > b.pad * 2 + 1:
            self._fan = RayFan(b, cfg.range_cells, self.pset.ray_step_deg)
        p = self._predicted_pad(view)
        xy = view.graph.xy[nodes]
        origins = b.flat_index(xy[:, 0], xy[:, 1])
        rays = ray_information(self._fan, b.belief_pad.ravel(), p, origins, self.pset.confidence_weight)
        return view_information(self._fan, rays, cfg.fov_deg)

    def _select_views(self, view: AgentView, rows: np.ndarray, cover: np.ndarray) -> list[Viewpoint]:
        """Weighted cover on predicted information; explorer's cover when it leaves every frontier out."""
        if rows.shape[0] == 0:
            return []
        nodes, local = np.unique(rows[:, 0], return_inverse=True)
        info = self.view_scores(view, nodes)[local, rows[:, 1]]
        self.last_info = info
        views = weighted_cover(rows, cover, info, self.pset)
        if not views:
            return greedy_cover(rows, cover, min_gain=self.pset.min_gain, max_views=self.pset.max_views)
        need = view.n_agents - len(views)
        if need > 0 and self.pset.fill_team:
            # fewer informative views than agents: the rest look at the frontier points left, explorer's way
            left = np.ones(cover.shape[1], dtype=bool)
            for v in views:
                left[v.covered] = False
            views += greedy_cover(rows, cover & left[None, :], min_gain=self.pset.min_gain, max_views=need)
        return views

    def _move_gain(self, view: AgentView, start_xy: tuple[int, int], end_xy: tuple[int, int]) -> MoveGain:
        """What the move could reveal: the unknown cells likely visible and free on the predicted map."""
        if self.pset.heading_min_p <= 0.0:
            return super()._move_gain(view, start_xy, end_xy)
        b = view.belief
        if self._fine_fan is None:
            self._fine_fan = RayFan(b, view.cfg.range_cells, 1.0)
        fan, p, flat = self._fine_fan, self._predicted_pad(view), b.belief_pad.ravel()

        def visible(c: tuple[int, int]) -> np.ndarray:
            return likely_visible(fan, flat, p, int(b.flat_index(c[0], c[1])), self.pset.heading_min_p)

        return MoveGain(b, view.cfg, start_xy, end_xy, view.heading_deg, visible=visible)
