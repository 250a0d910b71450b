"""The trainer's data (imitation dataset, SAC replay) as plain tensors, so a checkpoint loads with
`torch.load(weights_only=True)`: a run folder from someone else cannot run code when it is resumed.

Every field of the decisions becomes one tensor per field: arrays of varying length are concatenated along
their first axis with a length per decision (-1 where a decision has none, e.g. no privileged view), and the
scalars are one tensor each. The replay's transitions share decisions (the next decision of one transition is
the current one of another), so the replay is written as one table of distinct decisions plus (now, next) rows
into it, and read back with the same sharing.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import torch

from services.trainer.learner import Transition
from services.trainer.rollout import Decision_
from shared.errors import SwarmError
from shared.policy.records import ActionRecord, GraphRecord

FORMAT = 1
"""Version of this layout, checked when it is read."""

_GRAPH_FIELDS = ("node_inputs", "neighbours", "frontier_counts", "visited_bits")
_ACTION_FIELDS = ("current_edge", "bins", "mask")
_SCALARS = {"agent": torch.int64, "step": torch.int64, "label": torch.int64, "action": torch.int64,
            "reward": torch.float64, "done": torch.bool}


def _ragged(arrays: Sequence[np.ndarray | None], like: np.ndarray) -> dict[str, torch.Tensor]:
    """Concatenate arrays that differ only in their first axis; `like` gives dtype and trailing shape for an
    empty or all-None list."""
    real = [a for a in arrays if a is not None]
    data = np.concatenate(real) if real else np.zeros((0, *like.shape[1:]), dtype=like.dtype)
    lengths = [-1 if a is None else len(a) for a in arrays]
    return {"data": torch.from_numpy(np.ascontiguousarray(data)), "len": torch.tensor(lengths, dtype=torch.int64)}


def _split(part: dict[str, torch.Tensor]) -> list[np.ndarray | None]:
    data, lengths = part["data"].numpy(), part["len"].tolist()
    if sum(n for n in lengths if n > 0) != len(data):
        raise SwarmError("checkpoint data: lengths do not add up to the stored rows")
    out: list[np.ndarray | None] = []
    at = 0
    for n in lengths:
        out.append(None if n < 0 else data[at:at + n].copy())
        at += max(n, 0)
    return out


def decisions_to_tensors(decisions: Sequence[Decision_]) -> dict[str, Any]:
    """Plain-tensor form of `decisions` (see the module docstring)."""
    if not decisions:
        return {"format": FORMAT, "count": 0}
    first = decisions[0]
    out: dict[str, Any] = {"format": FORMAT, "count": len(decisions)}
    for name, dtype in _SCALARS.items():
        out[name] = torch.tensor([getattr(d, name) for d in decisions], dtype=dtype)
    for view in ("obs", "priv"):
        recs = [getattr(d, view) for d in decisions]
        out[view] = {f: _ragged([None if r is None else getattr(r, f) for r in recs], getattr(first.obs, f))
                     for f in _GRAPH_FIELDS}
        out[view]["current_index"] = torch.tensor([-1 if r is None else r.current_index for r in recs],
                                                  dtype=torch.int64)
    out["actions"] = {f: _ragged([getattr(d.actions, f) for d in decisions], getattr(first.actions, f))
                      for f in _ACTION_FIELDS}
    for name in ("team_nodes", "next_nodes"):
        arrays = [getattr(d, name) for d in decisions]
        out[name] = _ragged(arrays, next((a for a in arrays if a is not None), np.zeros(0, dtype=np.int64)))
    return out


def _array(x: np.ndarray | None, what: str, i: int) -> np.ndarray:
    if x is None:
        raise SwarmError(f"checkpoint data: decision {i} has no {what}")
    return x


def _graphs(part: dict[str, Any], count: int) -> list[GraphRecord | None]:
    cols = {f: _split(part[f]) for f in _GRAPH_FIELDS}
    index = part["current_index"].tolist()
    if any(len(c) != count for c in cols.values()) or len(index) != count:
        raise SwarmError("checkpoint data: fields of different lengths")
    return [None if cols["node_inputs"][i] is None else
            GraphRecord(node_inputs=_array(cols["node_inputs"][i], "node inputs", i),
                        neighbours=_array(cols["neighbours"][i], "neighbours", i),
                        frontier_counts=_array(cols["frontier_counts"][i], "frontier counts", i),
                        visited_bits=_array(cols["visited_bits"][i], "visited headings", i),
                        current_index=int(index[i]))
            for i in range(count)]


def decisions_from_tensors(blob: dict[str, Any]) -> list[Decision_]:
    """Decisions written by `decisions_to_tensors`.

    Raises:
        SwarmError: another format version, or fields missing or not fitting together.
    """
    if blob.get("format") != FORMAT:
        raise SwarmError(f"checkpoint data has format {blob.get('format')!r}; this version reads {FORMAT}")
    count = int(blob["count"])
    if count == 0:
        return []
    try:
        scalars = {name: blob[name].tolist() for name in _SCALARS}
        obs, priv = _graphs(blob["obs"], count), _graphs(blob["priv"], count)
        acts = {f: _split(blob["actions"][f]) for f in _ACTION_FIELDS}
        extra = {name: _split(blob[name]) for name in ("team_nodes", "next_nodes")}
    except (KeyError, AttributeError, TypeError) as e:
        raise SwarmError(f"checkpoint data is incomplete: {e!r}") from e
    if any(len(v) != count for v in (*scalars.values(), *acts.values(), *extra.values())):
        raise SwarmError("checkpoint data: fields of different lengths")
    out = []
    for i in range(count):
        o = obs[i]
        if o is None:
            raise SwarmError(f"checkpoint data: decision {i} has no observation")
        action = ActionRecord(current_edge=_array(acts["current_edge"][i], "action slots", i),
                              bins=_array(acts["bins"][i], "heading bins", i),
                              mask=_array(acts["mask"][i], "action mask", i))
        out.append(Decision_(agent=int(scalars["agent"][i]), step=int(scalars["step"][i]), obs=o, actions=action,
                             label=int(scalars["label"][i]), action=int(scalars["action"][i]),
                             reward=float(scalars["reward"][i]), done=bool(scalars["done"][i]),
                             priv=priv[i], team_nodes=extra["team_nodes"][i], next_nodes=extra["next_nodes"][i]))
    return out


def transitions_to_tensors(transitions: Iterable[Transition]) -> dict[str, Any]:
    """The replay as its distinct decisions plus (now, next) rows into them (next -1 at an episode's end)."""
    table: list[Decision_] = []
    row: dict[int, int] = {}

    def index(d: Decision_) -> int:
        if id(d) not in row:
            row[id(d)] = len(table)
            table.append(d)
        return row[id(d)]

    pairs = [(index(t.now), -1 if t.nxt is None else index(t.nxt)) for t in transitions]
    return {"decisions": decisions_to_tensors(table),
            "pairs": torch.tensor(pairs, dtype=torch.int64).reshape(-1, 2)}


def transitions_from_tensors(blob: dict[str, Any]) -> list[Transition]:
    """Transitions written by `transitions_to_tensors`, sharing decisions as they did.

    Raises:
        SwarmError: a row points outside the decision table.
    """
    table = decisions_from_tensors(blob["decisions"])
    pairs = blob["pairs"].tolist()
    if any(not 0 <= a < len(table) or not -1 <= b < len(table) for a, b in pairs):
        raise SwarmError("checkpoint data: a replay row points outside its decision table")
    return [Transition(now=table[a], nxt=None if b < 0 else table[b]) for a, b in pairs]
