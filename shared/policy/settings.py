"""Settings of the policy-backed planners, importable without torch (so a launcher can check a planner spec
before any process starts)."""

from __future__ import annotations

from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

WEIGHTS_DIR = Path(str(files("policy_weights")))
"""The shipped checkpoints, one folder per planner name: the `policy_weights` package (the repository's folder in
an editable install, the installed package's otherwise)."""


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
