"""Planners by name: every place that accepts a planner resolves it here.

A planner spec is a name, optionally followed by settings: `explorer:hysteresis_m=8,tie_weight=0.2`. Settings
are fields of the planner's settings dataclass, converted to the field's type.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable
from typing import Any

from shared.errors import UnknownPlanner
from shared.planning.explorer import ExplorerPlanner, ExplorerSettings
from shared.planning.mmpf import MMPFPlanner, MMPFSettings
from shared.planning.nbvp import NBVPPlanner, NBVPSettings
from shared.planning.nearest import NearestPlanner
from shared.planning.oracle import OraclePlanner, OracleSettings
from shared.planning.protocol import Planner

def _learned(name: str) -> Callable[..., Planner]:
    """Factory of a policy-backed planner; torch is imported only when one is made."""

    def make(settings: Any = None) -> Planner:
        from shared.policy.planner import LearnedPlanner

        return LearnedPlanner(name, settings)

    return make


def _learned_settings() -> type:
    from shared.policy.planner import LearnedSettings

    return LearnedSettings


_FACTORIES: dict[str, tuple[Callable[..., Planner], type | None]] = {
    "nearest": (NearestPlanner, None),
    "explorer": (ExplorerPlanner, ExplorerSettings),
    "mmpf": (MMPFPlanner, MMPFSettings),
    "nbvp": (NBVPPlanner, NBVPSettings),
    "oracle": (OraclePlanner, OracleSettings),
    "marvel": (_learned("marvel"), None),
    "learnt-greedy": (_learned("learnt-greedy"), None),
}
_LAZY_SETTINGS = {"marvel": _learned_settings, "learnt-greedy": _learned_settings}


def planner_names() -> list[str]:
    """Registered planner names, sorted."""
    return sorted(_FACTORIES)


def _parse_settings(name: str, settings_cls: type | None, text: str) -> Any:
    if settings_cls is None:
        raise UnknownPlanner(f"planner {name!r} takes no settings (got {text!r})")
    fields = {f.name: f for f in dataclasses.fields(settings_cls)}
    types = typing.get_type_hints(settings_cls)
    values: dict[str, Any] = {}
    for item in (t.strip() for t in text.split(",") if t.strip()):
        key, sep, raw = item.partition("=")
        if not sep or key not in fields:
            raise UnknownPlanner(f"planner {name!r}: unknown setting {key!r}; known: {', '.join(fields)}")
        kind = types[key]
        try:
            values[key] = (raw.lower() in ("1", "true", "yes")) if kind is bool else kind(raw)
        except (TypeError, ValueError) as exc:
            raise UnknownPlanner(f"planner {name!r}: bad value {raw!r} for {key}") from exc
    return settings_cls(**values)


def make_planner(spec: str) -> Planner:
    """A fresh planner instance from a spec `name` or `name:key=value,...`.

    Raises:
        UnknownPlanner: no planner has that name, or a setting is unknown; the message lists the known ones.
    """
    name, _, text = spec.partition(":")
    if name not in _FACTORIES:
        raise UnknownPlanner(f"unknown planner {name!r}; known: {', '.join(planner_names())}")
    factory, settings_cls = _FACTORIES[name]
    if settings_cls is None and name in _LAZY_SETTINGS:
        settings_cls = _LAZY_SETTINGS[name]()
    if not text:
        return factory()
    return factory(_parse_settings(name, settings_cls, text))
