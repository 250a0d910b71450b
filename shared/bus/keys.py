"""Key expressions of one mission: ids, the mission root, stream keys (from `shared.bus.streams`), liveliness.

All keys live under `marvel/<mission>/`, so missions on one router never see each other.
"""

from __future__ import annotations

import re
from typing import Any

from shared.bus.streams import Stream
from shared.errors import SwarmError

ID_RE = re.compile(r"^[a-z0-9_-]{1,32}$")
RUN_ID_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
"""Mission run ids (`20261216-154500-3fa2c1`)."""


def check_id(value: str, what: str = "id") -> str:
    """Validate an agent, service or mission id (one lower-case key chunk).

    Raises:
        SwarmError: the id is not `[a-z0-9_-]{1,32}`.
    """
    if not ID_RE.match(value):
        raise SwarmError(f"invalid {what} {value!r}: use 1-32 characters of a-z, 0-9, '_' or '-'")
    return value


class Keys:
    """Key builders of one mission."""

    def __init__(self, mission: str) -> None:
        self.mission = check_id(mission, "mission id")
        self.root = f"marvel/{mission}"

    def of(self, stream: Stream[Any], **parts: str) -> str:
        """The key of `stream` in this mission (missing parts: `*`)."""
        return stream.key(self.root, **parts)

    def alive(self, role: str = "*", instance: str = "*", zid: str = "*") -> str:
        """Liveliness tokens; the session id in the key makes duplicate instances visible."""
        return f"{self.root}/alive/{role}/{instance}/{zid}"

    def everything(self) -> str:
        """All keys of the mission (for monitors and recorders)."""
        return f"{self.root}/**"
