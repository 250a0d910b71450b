"""Planners by name: every place that accepts a planner resolves it here.

A planner spec is a name, optionally followed by settings: `explorer:hysteresis=8,tie_weight=0.2`. Settings
are fields of the planner's settings dataclass, converted to the field's type.

A planner of your own: `MODULE:FACTORY` (`mylab.planners:FrontierPlus`), where `MODULE` is importable (on
`PYTHONPATH`) and `FACTORY()` returns an object with the `Planner` protocol (a class with no required
arguments will do). Every service and benchmark that takes a planner spec takes such a one.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import typing
from collections.abc import Callable
from typing import Any

from shared.errors import UnknownPlanner
from shared.planning.explorer import ExplorerPlanner, ExplorerSettings
from shared.planning.mmpf import MMPFPlanner, MMPFSettings
from shared.planning.nbvp import NBVPPlanner, NBVPSettings
from shared.planning.nearest import NearestPlanner
from shared.planning.oracle import OraclePlanner, OracleSettings
from shared.planning.predictive import PredictivePlanner, PredictiveSettings
from shared.planning.protocol import Planner
from shared.policy.settings import LearnedSettings


def _learned(name: str) -> Callable[..., Planner]:
    """Factory of a policy-backed planner; torch is imported only when one is made."""

    def make(settings: Any = None) -> Planner:
        from shared.policy.planner import LearnedPlanner

        return LearnedPlanner(name, settings)

    return make


_FACTORIES: dict[str, tuple[Callable[..., Planner], type | None]] = {
    "nearest": (NearestPlanner, None),
    "explorer": (ExplorerPlanner, ExplorerSettings),
    "mmpf": (MMPFPlanner, MMPFSettings),
    "nbvp": (NBVPPlanner, NBVPSettings),
    "oracle": (OraclePlanner, OracleSettings),
    "predictive": (PredictivePlanner, PredictiveSettings),
    "marvel": (_learned("marvel"), LearnedSettings),
    "learnt-greedy": (_learned("learnt-greedy"), LearnedSettings),
}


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
            values[key] = _convert(kind, raw)
        except (TypeError, ValueError) as exc:
            raise UnknownPlanner(f"planner {name!r}: bad value {raw!r} for {key} ({_type_name(kind)})") from exc
    try:
        return settings_cls(**values)
    except (TypeError, ValueError) as exc:  # the settings' own range checks
        raise UnknownPlanner(f"planner {name!r}: {exc}") from exc


def _convert(kind: Any, raw: str) -> Any:
    if kind is bool:
        low = raw.lower()
        if low not in ("1", "true", "yes", "0", "false", "no"):
            raise ValueError(raw)
        return low in ("1", "true", "yes")
    value = kind(raw)
    if isinstance(value, float) and math.isnan(value):
        raise ValueError("NaN")
    return value


def _type_name(kind: Any) -> str:
    return getattr(kind, "__name__", str(kind))


def _is_import_spec(module: str, attr: str) -> bool:
    """Whether `module:attr` names a planner of the user's own (`pkg.mod:Factory`) rather than settings."""
    return bool(attr) and attr.isidentifier() and all(part.isidentifier() for part in module.split("."))


def _import_factory(module: str, attr: str) -> Callable[[], Planner]:
    """The factory `attr` of `module`.

    Raises:
        UnknownPlanner: the module cannot be imported or has no such callable.
    """
    try:
        factory = getattr(importlib.import_module(module), attr)
    except ImportError as e:
        raise UnknownPlanner(f"planner {module}:{attr}: cannot import {module} ({e})") from e
    except AttributeError as e:
        raise UnknownPlanner(f"planner {module}:{attr}: {module} has no {attr}") from e
    if not callable(factory):
        raise UnknownPlanner(f"planner {module}:{attr}: {attr} is not callable")
    return typing.cast(Callable[[], Planner], factory)


def parse_planner_spec(spec: str) -> tuple[str, Any]:
    """Check a spec `name` or `name:key=value,...` without making the planner: (name, settings or None).

    A policy-backed planner's weights file must exist. Cheap (no torch import), so a launcher checks every
    planner of a mission before it starts a process.

    Raises:
        UnknownPlanner: no planner has that name, a setting is unknown or has a bad value, or the weights of a
            learned planner are missing; the message lists the known names or settings.
    """
    name, _, text = spec.strip().partition(":")
    if name not in _FACTORIES and _is_import_spec(name, text):
        _import_factory(name, text)
        return spec.strip(), None
    if name not in _FACTORIES:
        raise UnknownPlanner(f"unknown planner {name!r}; known: {', '.join(planner_names())}")
    settings_cls = _FACTORIES[name][1]
    settings = _parse_settings(name, settings_cls, text) if text else None
    if settings_cls is LearnedSettings:
        path = (settings or LearnedSettings()).weights_path(name)
        if not path.is_file():
            raise UnknownPlanner(f"planner {name!r}: no weights file {path}")
    if settings_cls is PredictiveSettings:
        pset = settings or PredictiveSettings()
        if pset.predictor == "learned" and not pset.weights_path().is_file():
            raise UnknownPlanner(f"planner {name!r}: no predictor weights file {pset.weights_path()}")
    return name, settings


def needs_ground_truth(spec: str) -> bool:
    """Whether the planner of `spec` reads the ground truth (the clairvoyant ones): such a planner runs in the
    lockstep benchmark only, never in a mission. Cheap, like `parse_planner_spec`.

    Raises:
        UnknownPlanner: as `parse_planner_spec`.
    """
    name, settings = parse_planner_spec(spec)
    if name not in _FACTORIES:  # MODULE:FACTORY: its instance says
        return bool(getattr(make_planner(spec), "needs_ground_truth", False))
    factory, settings_cls = _FACTORIES[name]
    if settings_cls is not None and hasattr(settings_cls, "needs_ground_truth"):  # it depends on the settings
        return bool((settings or settings_cls()).needs_ground_truth)
    return bool(getattr(factory, "needs_ground_truth", False))


def make_planner(spec: str) -> Planner:
    """A fresh planner instance from a spec `name` or `name:key=value,...`.

    Raises:
        UnknownPlanner: as `parse_planner_spec`.
    """
    name, settings = parse_planner_spec(spec)
    if name not in _FACTORIES:
        module, _, attr = name.partition(":")
        return _import_factory(module, attr)()
    factory = _FACTORIES[name][0]
    return factory() if settings is None else factory(settings)
