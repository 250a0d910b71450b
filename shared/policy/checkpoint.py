"""Saving and loading policy weights: one small file holding the network configuration and its parameters."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

import torch
from pydantic import ConfigDict, Field, Strict

from shared.errors import SwarmError
from shared.policy.gat import PolicyNet


@dataclass(frozen=True)
class NetConfig:
    """Size of the networks (the reference: 128 wide, 6 encoder layers, 4 heads).

    A plain dataclass; the annotations (strict types, ranges) let pydantic check a `[net]` table of a config file.
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    dim: Annotated[int, Strict(), Field(ge=1)] = 128
    """Embedding width."""
    layers: Annotated[int, Strict(), Field(ge=1)] = 6
    """Graph-encoder layers."""
    heads: Annotated[int, Strict(), Field(ge=1)] = 4
    """Attention heads."""
    use_headings: Annotated[bool, Strict()] = True
    """False for Learnt-Greedy: no heading features, the policy picks a neighbour and the heading is greedy."""

    def policy(self) -> PolicyNet:
        """A fresh policy network of this size."""
        return PolicyNet(node_dim=6, dim=self.dim, layers=self.layers, heads=self.heads,
                         use_headings=self.use_headings)


def save_policy(path: str | Path, net: PolicyNet, cfg: NetConfig, meta: dict[str, Any] | None = None) -> Path:
    """Write the policy (configuration + float32 parameters) to `path`."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": "marvel-policy-v1", "net": asdict(cfg), "state_dict": net.state_dict(),
                "meta": meta or {}}, p)
    return p


def read_weights(path: str | Path, fmt: str, what: str, train_with: str) -> dict[str, Any]:
    """The plain-data contents (`torch.load(weights_only=True)`: no code runs) of a weights file of format `fmt`.

    Raises:
        SwarmError: the file is missing (with `train_with`, how to make it) or is not a `what` file.
    """
    p = Path(path)
    if not p.is_file():
        raise SwarmError(f"{p}: no {what} weights (train them with `{train_with}`)")
    blob = torch.load(p, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != fmt:
        raise SwarmError(f"{p}: not a {what} file")
    return blob


def load_policy(path: str | Path) -> tuple[PolicyNet, NetConfig, dict[str, Any]]:
    """Read a policy written by `save_policy`, in eval mode.

    Raises:
        SwarmError: the file is missing or is not a marvel policy.
    """
    blob = read_weights(path, "marvel-policy-v1", "policy", "marvel train")
    cfg = NetConfig(**blob["net"])
    net = cfg.policy()
    net.load_state_dict(blob["state_dict"])
    net.eval()
    return net, cfg, dict(blob.get("meta", {}))
