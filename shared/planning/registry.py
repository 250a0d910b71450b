"""Planners by name: every place that accepts a planner resolves it here."""

from __future__ import annotations

from collections.abc import Callable

from shared.errors import UnknownPlanner
from shared.planning.explorer import ExplorerPlanner
from shared.planning.nearest import NearestPlanner
from shared.planning.protocol import Planner

_FACTORIES: dict[str, Callable[[], Planner]] = {
    "nearest": NearestPlanner,
    "explorer": ExplorerPlanner,
}


def planner_names() -> list[str]:
    """Registered planner names, sorted."""
    return sorted(_FACTORIES)


def make_planner(name: str) -> Planner:
    """A fresh planner instance by name.

    Raises:
        UnknownPlanner: no planner has that name; the message lists the known ones.
    """
    try:
        return _FACTORIES[name]()
    except KeyError:
        raise UnknownPlanner(f"unknown planner {name!r}; known: {', '.join(planner_names())}") from None
