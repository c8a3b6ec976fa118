"""Fault injection between the rig's nodes and the bus, deterministic with a seed.

A :class:`FaultyIO` wraps the rig's :class:`hil.transport.frame_io.FrameIO` and behaves like one. Faults act on what the
rig sends (encoder frames dropped, delayed, duplicated, reordered, corrupted, frozen or glitched), on the
bus itself (the rig going away; a babbling node; a foreign node on the motor command ID; error frames),
or on a node (a latched motor driver fault). Each fault has a start time and a duration [s] on the rig's
clock, and its own random stream drawn from the run's seed, so a run is repeatable frame for frame.

Spec strings (``--fault``): ``NAME[:key=value,...]``, e.g. ``drop-encoder:rate=0.1``,
``delay-encoder:cycles=2``, ``stuck-encoder:at=3``, ``corrupt-encoder:rate=0.05,crc=keep``. ``at`` is an
alias of ``start``. A TOML scenario (``--faults FILE``) lists ``[[fault]]`` tables with ``name`` and the
same keys.
"""

from __future__ import annotations

import argparse
import math
import random
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from hil.errors import ParamsError
from hil.params import read_toml
from hil.protocol import Codec, EncoderSample, MotorCommand, default_codec

# name -> (allowed keys with defaults, one-line description)
FAULTS: dict[str, tuple[dict[str, Any], str]] = {
    "drop-encoder": ({"rate": 1.0, "burst": 1}, "drop encoder frames: each with probability rate, burst in a row"),
    "delay-encoder": ({"cycles": 1, "delay": 0.0}, "hold encoder frames back by cycles encoder periods (or delay s)"),
    "duplicate-encoder": ({"rate": 1.0}, "send encoder frames twice"),
    "reorder-encoder": ({"rate": 1.0}, "swap an encoder frame with the next one"),
    "corrupt-encoder": ({"rate": 1.0, "bits": 1, "crc": "break"},
                        "flip bits of encoder frames; crc=break leaves the CRC wrong, crc=keep recomputes it"),
    "stuck-encoder": ({}, "the encoder counts freeze (the frames keep coming, counter advancing)"),
    "glitch-encoder": ({"counts": 400, "axis": "pend", "samples": 1}, "add counts to samples (a jump)"),
    "driver-fault": ({}, "the motor driver latches a fault (0 V until re-armed)"),
    "bus-off": ({}, "the rig leaves the bus: nothing in or out"),
    "bus-errors": ({"rate": 1.0}, "error frames on the bus, rate per encoder period"),
    "babble": ({"id": 0x001, "per_cycle": 4}, "a babbling node floods a high-priority ID"),
    "foreign-command": ({"per_cycle": 1, "voltage": 5.0}, "a foreign node sends on the motor command ID"),
}
COMMON = {"start": 0.0, "duration": math.inf, "seed": 0}
_RANGES: dict[str, tuple[float, float]] = {
    "rate": (0.0, 1.0), "burst": (1, 10**6), "cycles": (0, 10**6), "delay": (0.0, 3600.0), "bits": (1, 64),
    "counts": default_codec().signal_limits("EncoderSample", "CartCount"), "samples": (1, 10**9), "id": (0, 0x7FF),
    "per_cycle": (0, 1000), "voltage": default_codec().signal_limits("MotorCommand", "Voltage"),
}


@dataclass(frozen=True)
class Fault:
    """One fault: its name, start [s], duration [s] and parameters."""

    name: str
    start: float = 0.0
    duration: float = math.inf
    params: dict[str, Any] = field(default_factory=dict)
    seed: int = 0

    def active(self, now: float) -> bool:
        """True while the fault acts at time ``now``."""
        return self.start <= now < self.start + self.duration

    def get(self, key: str) -> Any:
        """A parameter, or its default."""
        return self.params.get(key, FAULTS[self.name][0][key])


def _coerce(name: str, key: str, value: Any, default: Any) -> Any:
    try:
        if isinstance(default, str):
            return str(value)
        if isinstance(default, int) and not isinstance(default, bool):
            return int(value, 0) if isinstance(value, str) else int(value)
        return float(value)
    except (TypeError, ValueError):
        raise ParamsError(f"fault {name}: {key}={value!r} is not a valid value") from None


def make_fault(name: str, values: dict[str, Any]) -> Fault:
    """A :class:`Fault` from a name and key/values; :class:`ParamsError` naming a bad name or key."""
    if name not in FAULTS:
        raise ParamsError(f"unknown fault {name!r}; faults: {', '.join(FAULTS)}")
    allowed, _ = FAULTS[name]
    values = dict(values)
    if "at" in values:
        values["start"] = values.pop("at")
    common = {k: _coerce(name, k, values.pop(k), d) for k, d in COMMON.items() if k in values}
    for key in values:
        if key not in allowed:
            raise ParamsError(f"fault {name}: unknown key {key!r}; keys: {', '.join([*allowed, *COMMON, 'at'])}")
    params = {k: _coerce(name, k, v, allowed[k]) for k, v in values.items()}
    for key, (lo, hi) in _RANGES.items():
        if key in params and not (lo <= params[key] <= hi):  # also refuses NaN
            raise ParamsError(f"fault {name}: {key} must be within [{lo:g}, {hi:g}], got {params[key]!r}")
    if params.get("crc", "break") not in ("break", "keep"):
        raise ParamsError(f"fault {name}: crc must be break or keep")
    if params.get("axis", "pend") not in ("pend", "cart"):
        raise ParamsError(f"fault {name}: axis must be pend or cart")
    start, duration = common.get("start", 0.0), common.get("duration", math.inf)
    if not (math.isfinite(start) and start >= 0 and duration > 0):
        raise ParamsError(f"fault {name}: start must be >= 0 and duration > 0")
    return Fault(name=name, start=start, duration=duration, params=params, seed=int(common.get("seed", 0)))


def parse_fault(spec: str) -> Fault:
    """``NAME[:key=value,...]`` -> :class:`Fault`."""
    name, _, rest = spec.strip().partition(":")
    values: dict[str, Any] = {}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, sep, value = item.partition("=")
        if not sep:
            raise ParamsError(f"fault {spec!r}: expected key=value, got {item!r}")
        values[key.strip()] = value.strip()
    return make_fault(name, values)


def load_faults(path: str | Path) -> list[Fault]:
    """The ``[[fault]]`` tables of a TOML scenario file."""
    data = read_toml(path)
    tables = data.get("fault", [])
    if not isinstance(tables, list) or set(data) - {"fault"}:
        raise ParamsError(f"{path}: expected only [[fault]] tables")
    out = []
    for i, t in enumerate(tables):
        if not isinstance(t, dict) or "name" not in t:
            raise ParamsError(f"{path}: fault #{i + 1} needs a name")
        t = dict(t)
        out.append(make_fault(str(t.pop("name")), t))
    return out


class FaultyIO:
    """A FrameIO look-alike that applies ``faults`` to the rig's traffic. ``now()`` is the rig's clock."""

    def __init__(self, io: Any, faults: list[Fault], *, now: Callable[[], float], seed: int = 0,
                 codec: Codec | None = None, encoder_period: float = 0.001) -> None:
        self.io = io
        self.faults = faults
        self.now = now
        self.codec = codec or default_codec()
        self.encoder_id = self.codec.frame_id("EncoderSample")
        self.command_id = self.codec.frame_id("MotorCommand")
        self.encoder_period = encoder_period
        self.rngs = [random.Random(f"{seed}/{i}/{f.name}/{f.seed}") for i, f in enumerate(faults)]
        self.injected: Counter[str] = Counter()
        self._held: list[tuple[float, int, bytes]] = []  # (release time, id, data)
        self._reorder: tuple[int, bytes] | None = None
        self._burst_left = [0] * len(faults)
        self._stuck: EncoderSample | None = None
        self._glitched = [0] * len(faults)
        self._foreign_counter = 0
        self._fired: set[int] = set()
        self.rig: Any = None  # set by attach(): node-level faults need the rig

    # the FrameIO surface ---------------------------------------------------------------------------
    @property
    def stats(self) -> Counter[str]:
        """The wrapped FrameIO's counters."""
        return self.io.stats

    @property
    def last_error(self) -> str | None:
        """The wrapped FrameIO's last error."""
        return self.io.last_error

    def state(self) -> str:
        """Bus state ('bus-off' while the rig is off the bus)."""
        return "bus-off" if self._active("bus-off") else self.io.state()

    def shutdown(self) -> None:
        """Shut the wrapped bus down."""
        self.io.shutdown()

    def attach(self, rig: Any) -> None:
        """Give node-level faults (driver-fault) the rig."""
        self.rig = rig

    def _active(self, name: str) -> list[int]:
        t = self.now()
        return [i for i, f in enumerate(self.faults) if f.name == name and f.active(t)]

    def _send(self, arb: int, data: bytes, kind: str | None = None) -> bool:
        if kind:
            self.injected[kind] += 1
        return self.io.send(arb, data)

    def recv(self, timeout: float = 0.0) -> can.Message | None:
        """Frames for the rig; none reach it while it is off the bus."""
        msg = self.io.recv(timeout)
        if msg is not None and self._active("bus-off"):
            self.injected["bus_off_lost_rx"] += 1
            return None
        return msg

    def send(self, arbitration_id: int, data: bytes) -> bool:
        """A frame from the rig's nodes, through the active faults."""
        self.pump()
        if self._active("bus-off"):
            self.injected["bus_off_lost_tx"] += 1
            return True  # the node does not know; the frame never reaches the bus
        if arbitration_id != self.encoder_id:
            return self.io.send(arbitration_id, data)
        return self._encoder_frame(data)

    # encoder-frame faults ----------------------------------------------------------------------------
    def _encoder_frame(self, data: bytes) -> bool:
        t = self.now()
        data = self._rewrite_counts(data, t)
        for i in self._active("drop-encoder"):
            f, rng = self.faults[i], self.rngs[i]
            if self._burst_left[i] > 0 or rng.random() < f.get("rate"):
                self._burst_left[i] = (self._burst_left[i] or int(f.get("burst"))) - 1
                self.injected["dropped_encoder"] += 1
                return True
        for i in self._active("corrupt-encoder"):
            f, rng = self.faults[i], self.rngs[i]
            if rng.random() < f.get("rate"):
                data = self._corrupt(data, rng, int(f.get("bits")), f.get("crc") == "keep")
        for i in self._active("delay-encoder"):
            f = self.faults[i]
            hold = f.get("delay") or f.get("cycles") * self.encoder_period
            self._held.append((t + hold - 1e-9, self.encoder_id, data))
            self.injected["delayed_encoder"] += 1
            return True
        for i in self._active("reorder-encoder"):
            if self._reorder is None and self.rngs[i].random() < self.faults[i].get("rate"):
                self._reorder = (self.encoder_id, data)
                self.injected["reordered_encoder"] += 1
                return True
        ok = self.io.send(self.encoder_id, data)
        if self._reorder is not None:  # the held-back frame goes out after its successor
            self.io.send(*self._reorder)
            self._reorder = None
        for i in self._active("duplicate-encoder"):
            if self.rngs[i].random() < self.faults[i].get("rate"):
                self._send(self.encoder_id, data, "duplicated_encoder")
        return ok

    def _rewrite_counts(self, data: bytes, t: float) -> bytes:
        stuck = self._active("stuck-encoder")
        glitch = [i for i in self._active("glitch-encoder") if self._glitched[i] < self.faults[i].get("samples")]
        if not stuck and not glitch:
            self._stuck = None
            return data
        try:
            rec = self.codec.decode(self.encoder_id, data)
        except ValueError:
            return data
        cart, pend = rec.cart_count, rec.pend_count
        if stuck:
            if self._stuck is None:
                self._stuck = rec
            cart, pend = self._stuck.cart_count, self._stuck.pend_count
            self.injected["stuck_encoder"] += 1
        for i in glitch:
            f = self.faults[i]
            if f.get("axis") == "pend":
                pend += int(f.get("counts"))
            else:
                cart += int(f.get("counts"))
            self._glitched[i] += 1
            self.injected["glitched_encoder"] += 1
        lo, hi = (int(v) for v in self.codec.signal_limits("EncoderSample", "CartCount"))
        rec = EncoderSample(max(lo, min(hi, cart)), max(lo, min(hi, pend)), rec.counter)
        return self.codec.encode(rec)[1]

    def _corrupt(self, data: bytes, rng: random.Random, bits: int, keep_crc: bool) -> bytes:
        b = bytearray(data)
        crc = self.codec.crc_bits(self.encoder_id) if keep_crc else range(0)
        flippable = [k for k in range(8 * len(b)) if k not in crc]  # keep: flip outside the CRC, then reseal
        for _ in range(max(1, bits)):
            k = flippable[rng.randrange(len(flippable))]
            b[k // 8] ^= 1 << (k % 8)
        if keep_crc:
            b = bytearray(self.codec.reseal(self.encoder_id, bytes(b)))
            self.injected["corrupted_encoder_crc_kept"] += 1
        else:
            self.injected["corrupted_encoder_crc_broken"] += 1
        return bytes(b)

    # bus- and node-level faults, run from the rig's tick ---------------------------------------------
    def pump(self) -> None:
        """Release delayed frames and run the time-driven faults; call at least once per encoder period."""
        t = self.now()
        if self._held:
            due = [h for h in self._held if h[0] <= t]
            self._held = [h for h in self._held if h[0] > t]
            off = bool(due) and bool(self._active("bus-off"))
            for _, arb, data in due:
                if off:  # a delayed frame falling due while the rig is off the bus never reaches it
                    self.injected["bus_off_lost_tx"] += 1
                else:
                    self.io.send(arb, data)
        for i in self._active("driver-fault"):
            if self.rig is not None and i not in self._fired:
                self.rig.driver.fault()
                self._fired.add(i)
                self.injected["driver_fault"] += 1

    def on_period(self) -> None:
        """Once per encoder period: the babbling node and the foreign sender."""
        self.pump()
        for i in self._active("bus-errors"):
            if self.rngs[i].random() < self.faults[i].get("rate"):
                self.injected["error_frames"] += 1
                self.io.send_message(can.Message(arbitration_id=0x004, data=bytes(8), is_error_frame=True))
        for i in self._active("babble"):
            f = self.faults[i]
            for _ in range(int(f.get("per_cycle"))):
                payload = bytes(self.rngs[i].randrange(256) for _ in range(8))
                self._send(int(f.get("id")), payload, "babble_frames")
        for i in self._active("foreign-command"):
            f = self.faults[i]
            for _ in range(int(f.get("per_cycle"))):
                arb, data = self.codec.encode(MotorCommand(float(f.get("voltage")), True, self._foreign_counter))
                self._foreign_counter = (self._foreign_counter + 7) % 16
                self._send(arb, data, "foreign_commands")


def add_fault_arguments(p: argparse.ArgumentParser) -> None:
    """``--fault NAME[:k=v,...]`` (repeatable) and ``--faults FILE.toml``."""
    p.add_argument("--fault", dest="fault_specs", action="append", default=[], metavar="NAME[:key=value,...]",
                   help=f"inject a fault in the simulated rig (repeatable): {', '.join(FAULTS)}")
    p.add_argument("--faults", dest="fault_file", metavar="FILE.toml", help="a fault scenario ([[fault]] tables)")


def faults_from_args(args: argparse.Namespace) -> list[Fault]:
    """The faults given by :func:`add_fault_arguments` options; :class:`ParamsError` for a bad one."""
    faults = [parse_fault(s) for s in args.fault_specs]
    if args.fault_file:
        faults += load_faults(args.fault_file)
    return faults
