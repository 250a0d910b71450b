"""Settings of the policy-backed planners, importable without torch (so a launcher can check a planner spec
before any process starts)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parents[2] / "policy_weights"
"""The project's shipped checkpoints, one folder per planner name."""


@dataclass(frozen=True)
class LearnedSettings:
    """Where the weights are and how to act."""

    weights: str = ""
    """Policy file; empty: `policy_weights/<planner name>/policy.pt` of the project."""
    sample: bool = False
    """Sample from the policy instead of taking its most likely action."""

    def weights_path(self, planner_name: str) -> Path:
        """The policy file this planner loads."""
        return Path(self.weights) if self.weights else WEIGHTS_DIR / planner_name / "policy.pt"
