"""The radio plan of a fleet: which drones share which Crazyradio, and on which channel and data rate, with what
is wrong with it. `marvel fleet check FILE` prints it; the radio bridge checks it before it opens a link
(warnings are logged, errors refuse the start).

A `radio://N/CHANNEL/RATE/ADDRESS` URI names the dongle N (its index, or its serial number), the channel (0-125:
2400 + CHANNEL MHz), the data rate (250K, 1M or 2M) and the 5-byte address (hex; cflib's default E7E7E7E7E7, and
shorter addresses padded with zeros on the left, as cflib does). `udp://` URIs are virtual Crazyflies
(`marvel virtual-cf`). They, and any other scheme, are listed but not radio-checked; only an identical URI is an
error for them.

How cflib (0.1.34, the Python radio driver) shares a Crazyradio: one thread per dongle (`RadioManager`,
`_SharedRadio`) sends every link's packets in turn. Before each packet it sets that link's channel, address and
data rate; each change is a USB control transfer, skipped when the value is already set. So the drones of one
radio share its packet rate, and drones on one radio with different channels or data rates cost extra USB
transfers on every switch. Links on different dongles have different threads and run in parallel.
"""

from __future__ import annotations

import binascii
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

from services.bridge_cf.fleet import LoadedFleet, read_fleet
from services.fleet.mocap import MocapSettings
from services.fleet.settings import DroneEntry
from shared.errors import SwarmError

MAX_DRONES_PER_RADIO = 4
"""More drones than this on one Crazyradio warns. Bitcraze's guidance for a swarm is about 4-5 Crazyflies per
Crazyradio at 2M for position-controlled flight with logging. Every drone on a radio shares that radio's packet rate
(see the module docstring): the high-level commands, the watchdog renewals and each drone's pose-and-battery log
block (20 Hz at the default `log_period_ms`). Beyond four, the shared link adds latency to the e-stop and to
telemetry."""

CHANNEL_SPACING_2M = 2
"""Radios at least this many channels apart when either one runs at 2M. Channels are 1 MHz apart, but the nRF24
radio of the Crazyradio and the Crazyflie occupies about 2 MHz at 2 Mbps. Nordic's nRF24L01+ datasheet asks for 2 MHz
channel spacing at 2 Mbps so that channels do not overlap. Closer radios hear each other's packets as noise, which
shows up as lost packets and retries."""

CHANNEL_SPACING = 1
"""Radios at least this many channels apart at 250K and 1M: the signal is about 1 MHz wide, so any two different
channels do not overlap. Two radios on the same channel always share the air and collide."""

RADIO_CHANNELS = range(126)
"""The Crazyradio's channels (2400-2525 MHz)."""

DATA_RATES = ("250K", "1M", "2M")
"""What cflib's radio driver understands. It reads any other text as 2M without a word, so this check refuses it."""

MOCAP_PACKETS_PER_RADIO = 400
"""More external-pose packets per second than this on one Crazyradio warns (drones on it x `mocap.rate_hz`; one
packet per drone per pose, as cflib sends them). A budget set here, not measured on hardware: cflib's radio driver
makes about 1,000 packet exchanges a second per dongle over USB, and the rest is for the commands and for polling
the drones' telemetry, which rides on the acknowledgements."""

DEFAULT_ADDRESS = "E7E7E7E7E7"
"""cflib's address for a URI that gives none."""


@dataclass(frozen=True)
class RadioLink:
    """One drone's radio link, parsed from its URI.

    Attributes:
        radio: The Crazyradio: its index (`0`) or serial number.
        channel: 0-125 (2400 + channel MHz).
        data_rate: `250K`, `1M` or `2M`.
        address: 10 hex digits, upper case.
    """

    name: str
    uri: str
    radio: str
    channel: int
    data_rate: str
    address: str


def parse_radio_uri(uri: str) -> tuple[str, int, str, str]:
    """(radio, channel, data rate, address) of a `radio://` URI, read as cflib reads it (defaults included: channel
    2, 2M, E7E7E7E7E7).

    Raises:
        ValueError: no radio given, a channel outside 0-125, an unknown data rate or an address that is not up to 10
            hex digits (the message says which).
    """
    parsed = urlparse(uri)
    if parsed.scheme != "radio" or not parsed.netloc:
        raise ValueError("expected radio://RADIO/CHANNEL/RATE/ADDRESS")
    parts = [p for p in parsed.path.strip("/").split("/") if p] if parsed.path.strip("/") else []
    if len(parts) > 3:
        raise ValueError("too many parts after the radio (expected CHANNEL/RATE/ADDRESS)")
    channel_text = parts[0] if parts else "2"
    if not channel_text.isdigit() or int(channel_text) not in RADIO_CHANNELS:
        raise ValueError(f"channel {channel_text!r} is not a number 0-125")
    rate = parts[1] if len(parts) > 1 else "2M"
    if rate not in DATA_RATES:
        raise ValueError(f"data rate {rate!r} is not one of {', '.join(DATA_RATES)}")
    address = parts[2].upper() if len(parts) > 2 else DEFAULT_ADDRESS
    try:
        if len(address) > 10:
            raise ValueError
        binascii.unhexlify(address.rjust(10, "0"))
    except ValueError:
        raise ValueError(f"address {parts[2]!r} is not up to 10 hex digits") from None
    return parsed.netloc.upper(), int(channel_text), rate, address.rjust(10, "0")


def _radio_order(radio: str) -> tuple[int, int, str]:
    return (0, int(radio), "") if radio.isdigit() else (1, 0, radio)


@dataclass
class RadioPlan:
    """The fleet's links by radio, and what is wrong with them.

    Attributes:
        radios: Radio -> its drones' links, in file order.
        virtual: (name, uri) of the `udp://` drones (virtual Crazyflies).
        other: (name, uri) of drones on any other link (USB, TCP, ...).
        warnings: One line each: a radio with more than `MAX_DRONES_PER_RADIO`, one radio on several channels or
            rates, radios on channels closer than the spacing.
        errors: One line each: two drones on one channel, data rate and address (one Crazyflie would answer
            both), the same URI twice, a malformed radio URI.
    """

    radios: dict[str, list[RadioLink]] = field(default_factory=dict)
    virtual: list[tuple[str, str]] = field(default_factory=list)
    other: list[tuple[str, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        """The plan as text: one block per radio (its channels and rates, then one line per drone), the virtual
        and other links, then the warnings and errors."""
        out = []
        for radio, links in self.radios.items():
            channels = ", ".join(str(c) for c in sorted({lk.channel for lk in links}))
            rates = ", ".join(sorted({lk.data_rate for lk in links}, key=DATA_RATES.index))
            out.append(f"radio {radio}: channel{'s' if ',' in channels else ''} {channels}, {rates}, "
                       f"{len(links)} drone{'s' if len(links) != 1 else ''}")
            out += [f"  {lk.name}: {lk.uri}" for lk in links]
        if self.virtual:
            out.append(f"virtual Crazyflies (udp://, not radio-checked), {len(self.virtual)}:")
            out += [f"  {name}: {uri}" for name, uri in self.virtual]
        if self.other:
            out.append(f"other links (not radio-checked), {len(self.other)}:")
            out += [f"  {name}: {uri}" for name, uri in self.other]
        return out + [f"warning: {w}" for w in self.warnings] + [f"error: {e}" for e in self.errors]


def _spacing(a: RadioLink, b: RadioLink) -> int:
    return CHANNEL_SPACING_2M if "2M" in (a.data_rate, b.data_rate) else CHANNEL_SPACING


def plan_radios(drones: Sequence[DroneEntry], mocap: MocapSettings | None = None) -> RadioPlan:
    """The radio plan of these drones, with their external poses where `mocap` tracks them (see `RadioPlan` for
    what it warns about and refuses)."""
    plan = RadioPlan()
    seen_uri: dict[str, str] = {}
    seen_air: dict[tuple[int, str, str], RadioLink] = {}
    for d in drones:
        scheme = urlparse(d.uri).scheme
        if scheme != "radio":  # a radio URI is compared by what goes on the air, below
            if d.uri in seen_uri:
                plan.errors.append(f"{seen_uri[d.uri]} and {d.name} have the same URI {d.uri}")
                continue
            seen_uri[d.uri] = d.name
            (plan.virtual if scheme == "udp" else plan.other).append((d.name, d.uri))
            continue
        try:
            link = RadioLink(d.name, d.uri, *parse_radio_uri(d.uri))
        except ValueError as e:
            plan.errors.append(f"{d.name}: {d.uri}: {e}")
            continue
        air = (link.channel, link.data_rate, link.address)
        if air in seen_air:
            first = seen_air[air]
            plan.errors.append(f"{first.name} and {d.name} share channel {link.channel}, {link.data_rate}, address "
                               f"{link.address} ({first.uri}, {d.uri}): one Crazyflie would answer both")
        seen_air.setdefault(air, link)
        plan.radios.setdefault(link.radio, []).append(link)
    plan.radios = dict(sorted(plan.radios.items(), key=lambda kv: _radio_order(kv[0])))
    for radio, links in plan.radios.items():
        if len(links) > MAX_DRONES_PER_RADIO:
            plan.warnings.append(f"radio {radio} serves {len(links)} drones, more than {MAX_DRONES_PER_RADIO} "
                                 f"(Bitcraze: about 4-5 per Crazyradio at 2M with logging); give the others a "
                                 f"radio of their own")
        tracked = [lk for lk in links if mocap is not None and lk.name in mocap.bodies]
        if mocap is not None and len(tracked) * mocap.rate_hz > MOCAP_PACKETS_PER_RADIO:
            plan.warnings.append(f"radio {radio} would send {len(tracked) * mocap.rate_hz:.0f} external poses per "
                                 f"second ({len(tracked)} drones x {mocap.rate_hz:g} Hz), more than "
                                 f"{MOCAP_PACKETS_PER_RADIO}: lower mocap.rate_hz or give drones another radio")
        modes = sorted({(lk.channel, lk.data_rate) for lk in links})
        if len(modes) > 1:
            plan.warnings.append(f"radio {radio} serves several channels or data rates "
                                 f"({', '.join(f'{c} {r}' for c, r in modes)}): cflib re-tunes the dongle for each "
                                 f"switch, which slows every drone on it; put one radio's drones on one channel and "
                                 f"rate")
    radios = list(plan.radios)
    for i, r1 in enumerate(radios):
        for r2 in radios[i + 1:]:
            pairs = {(a.channel, a.data_rate, b.channel, b.data_rate): _spacing(a, b)
                     for a in plan.radios[r1] for b in plan.radios[r2]}
            for (c1, d1, c2, d2), need in sorted(pairs.items()):
                if abs(c1 - c2) < need:
                    plan.warnings.append(f"radio {r1} (channel {c1}, {d1}) and radio {r2} (channel {c2}, {d2}) are "
                                         f"{abs(c1 - c2)} channel{'s' if abs(c1 - c2) != 1 else ''} apart, closer "
                                         f"than {need}: their packets interfere; move one radio's drones further")
    return plan


def read_checked(path: str | Path) -> tuple[LoadedFleet, RadioPlan]:
    """A fleet file of either format (`read_fleet`) and its radio plan, refused when the plan has errors: what the
    radio bridge and `marvel up --bridge crazyflie` fly.

    Raises:
        SwarmError: the file cannot be used, or its plan has errors (all of them, in one line).
    """
    loaded = read_fleet(path)
    plan = plan_radios(loaded.fleet.drones, loaded.fleet.mocap)
    if plan.errors:
        raise SwarmError(f"{path}: radio plan: " + "; ".join(plan.errors) + " (see `marvel fleet check FILE`)")
    return loaded, plan
