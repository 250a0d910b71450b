"""The small exception hierarchy of marvel-swarm."""

from __future__ import annotations


class SwarmError(Exception):
    """Base class of every error raised on purpose by marvel-swarm."""


class MapError(SwarmError):
    """A map file or map specification cannot be used; the message names the file and the reason."""


class WorldError(SwarmError):
    """An exploration episode cannot be set up (for example fewer start nodes than agents)."""


class InvalidDecision(SwarmError):
    """A planner asked for a move the world does not allow (not a graph neighbour, unknown node, NaN heading)."""


class UnknownPlanner(SwarmError):
    """No planner is registered under the requested name."""


class ConfigError(SwarmError, ValueError):
    """A setting is out of its domain (a FoV of 0, a negative range, an empty team); the message names the
    setting and the value. Also a ValueError, so callers that check values keep working."""
