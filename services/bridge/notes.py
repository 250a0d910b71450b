"""What a bridge tells the mission about its drones: the fleet core's own decisions (pre-flight battery checks,
telemetry timeouts, goals refused or lost, links reopened) as `DroneNote`s for the monitors and the report.

Pure: `NoteFilter.due(events, now_s)` takes the core's new events and gives the notes to publish; one text
repeated for a drone (a bad pose sample at 20 Hz) goes out at most once per `REPEAT_S`, the rest are counted.
Events about every drone at once (`*`: the emergency stop) are not notes: the e-stop has its own message.
"""

from __future__ import annotations

from dataclasses import dataclass, field

REPEAT_S = 5.0
"""The same note for the same drone at most this often [s]."""
NOTE_CHARS = 300
"""A note's longest text (`DroneNote.what`); a longer event is cut."""


@dataclass
class NoteFilter:
    """Which of the fleet core's events become notes.

    Attributes:
        seen: The core's event count already taken (`FleetCore.n_events`).
        suppressed: Repeats not published (within `REPEAT_S` of the same note).
    """

    seen: int = 0
    suppressed: int = 0
    _last_s: dict[tuple[str, str], float] = field(default_factory=dict)

    def due(self, events: list[tuple[float, str, str]], now_s: float) -> list[tuple[str, str]]:
        """(drone, text) of each event to publish now, in order [now_s: any monotonic clock, s]."""
        out = []
        for _t, name, what in events:
            if name == "*":
                continue
            text = what[:NOTE_CHARS] or "-"
            last = self._last_s.get((name, text))
            if last is not None and now_s - last < REPEAT_S:
                self.suppressed += 1
                continue
            self._last_s[(name, text)] = now_s
            out.append((name, text))
        return out
