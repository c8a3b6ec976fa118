"""Bad input: random frames into both nodes, random configuration and fault specs, malformed command lines.

No exception escapes a node, every frame is counted exactly once, a flood of frames that avoids the
loop's own IDs leaves the pendulum balanced, and bad configuration or arguments end in a clear error
(:class:`hil.errors.ParamsError`; exit code 2 and no traceback), never a crash.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import uuid
from collections import Counter
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, assume, event, example, given, settings
from hypothesis import strategies as st

from firmware_sim.driver import MotorDriver
from firmware_sim.faults import COMMON, FAULTS, FaultyIO, parse_fault
from firmware_sim.nodes import DriverNode
from hil import params
from hil.app.sim import SimConfig, run_sim
from hil.errors import ParamsError
from hil.node.rig_io import DROPPED, RigInterface
from hil.protocol import DROP_REASONS, EncoderSample, Heartbeat, MotorCommand, NodeState, default_codec
from hil.transport import BusOptions, FrameIO, open_bus

from .conftest import cached_design

P = params.load("default")
CODEC = default_codec()
LOOP_IDS = frozenset(CODEC.ids.values())
REPO = Path(__file__).resolve().parents[1]
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

DRIVER_KEYS = {"ok", "ignored", "unknown_id", "bad_length", "bad_crc", "bad_value", "bad_counter_repeat",
               "bad_counter_late", "bad_counter_jump", "error_frame", "remote", "extended"}
CONTROLLER_KEYS = {"EncoderSample", "DriverStatus", "Heartbeat_hil", "Heartbeat_encoder", "Heartbeat_driver",
                   "foreign_command", "stale_sample", "counter_jump", "unknown_id", "bad_length", "bad_crc",
                   "bad_value", "error_frame", "remote", "extended"}


# -- frames ------------------------------------------------------------------------------------------------
def message(arb: int, data: bytes, *, extended: bool = False, remote: bool = False, error: bool = False) -> can.Message:
    """A python-can message as a backend would hand it over (the constructor does not check it)."""
    return can.Message(arbitration_id=arb, data=b"" if remote else data, dlc=len(data), is_extended_id=extended,
                       is_remote_frame=remote, is_error_frame=error)


records = st.one_of(
    st.builds(MotorCommand, st.floats(-30, 30), st.booleans(), st.integers(0, 15), st.integers(0, 255)),
    st.builds(EncoderSample, st.integers(-(2**23), 2**23 - 1), st.integers(-(2**23), 2**23 - 1), st.integers(0, 255)),
    st.builds(Heartbeat, st.sampled_from(["hil", "encoder", "driver"]), st.sampled_from(list(NodeState)),
              st.integers(0, 255)),
)


@st.composite
def our_frames(draw: st.DrawFn) -> can.Message:
    """A frame of the protocol, intact or with one byte changed, cut short or padded."""
    arb, data = CODEC.encode(draw(records))
    data = bytearray(data)
    how = draw(st.sampled_from(["intact", "byte", "cut", "pad"]))
    if how == "byte" and data:
        data[draw(st.integers(0, len(data) - 1))] ^= draw(st.integers(1, 255))
    elif how == "cut":
        data = data[: draw(st.integers(0, len(data)))]
    elif how == "pad":
        data += draw(st.binary(max_size=8 - len(data)))
    return message(arb, bytes(data))


payloads = st.binary(max_size=8)
std_ids = st.one_of(st.integers(0, 0x7FF), st.sampled_from(sorted(LOOP_IDS)))
any_frames = st.one_of(
    our_frames(),
    st.builds(message, std_ids, payloads),
    st.builds(lambda a, d: message(a, d, extended=True), st.integers(0, 0x1FFFFFFF), payloads),
    st.builds(lambda a, d, e: message(a, d, remote=True, extended=e), std_ids, payloads, st.booleans()),
    st.builds(lambda a, d: message(a, d, error=True), st.integers(0, 0x1FFFFFFF), payloads),
)


@FUZZ
@given(st.lists(any_frames, max_size=60))
def test_the_driver_node_counts_every_frame_once_and_never_exceeds_its_limit(frames: list[can.Message]):
    driver = MotorDriver(P.driver)
    node = DriverNode(None, CODEC, driver)  # type: ignore[arg-type]  # on_frame never touches the bus
    for k, frame in enumerate(frames):
        key = node.on_frame(frame, now=k * 1e-3)
        assert key in DRIVER_KEYS
        assert abs(driver.output()) <= P.driver.v_limit
    assert sum(node.stats.values()) == len(frames)
    assert node.stats["ok"] + node.stats["bad_counter_repeat"] + node.stats["bad_counter_late"] + \
        node.stats["bad_counter_jump"] == sum(isinstance(CODEC.classify(f)[0], MotorCommand) for f in frames)


@FUZZ
@given(any_frames)
def test_the_codec_drops_a_frame_only_for_a_listed_reason(frame: can.Message):
    rec, reason = CODEC.classify(frame)
    assert (rec is not None and reason == "ok") or (rec is None and reason in DROP_REASONS)


def test_the_summary_reports_every_controller_key_but_the_accepted_kinds_as_dropped():
    accepted = {"EncoderSample", "DriverStatus", "Heartbeat_hil", "Heartbeat_encoder", "Heartbeat_driver"}
    assert set(DROPPED) == CONTROLLER_KEYS - accepted
    faults = [parse_fault("duplicate-encoder:rate=0.3"), parse_fault("corrupt-encoder:rate=0.1,crc=break")]
    res = run_sim(P, cached_design("default"), SimConfig(duration=0.3, faults=faults))
    frames = res.summary["frames"]["controller"]
    from_rx = {k: v for k, v in frames["received"].items() if k not in accepted}
    assert {"stale_sample", "bad_crc"} <= set(from_rx)
    assert {k: v for k, v in frames["dropped"].items() if k in DROPPED} == from_rx


@FUZZ
@given(st.lists(st.lists(any_frames, max_size=20), max_size=5))
def test_the_controller_counts_every_frame_it_reads_once(batches: list[list[can.Message]]):
    channel = f"fuzz-{uuid.uuid4().hex[:12]}"
    tx = open_bus(BusOptions.virtual(channel))
    rx = open_bus(BusOptions.virtual(channel))
    try:
        now = [0.0]
        rig = RigInterface(FrameIO(rx, time_source=lambda: now[0]), CODEC, P.encoders)
        errors = 0
        for k, batch in enumerate(batches):
            for frame in batch:
                tx.send(frame)
            now[0] = k * 1e-3
            reading = rig.read(now[0])
            assert reading.bus_errors == sum(f.is_error_frame for f in batch)
            assert reading.foreign_commands == sum(isinstance(CODEC.classify(f)[0], MotorCommand) for f in batch)
            errors += reading.bus_errors
        n = sum(len(b) for b in batches)
        assert set(rig.rx) <= CONTROLLER_KEYS
        assert sum(rig.rx.values()) == n == rig.io.stats["rx"]
        assert rig.rx["error_frame"] == errors
    finally:
        tx.shutdown()
        rx.shutdown()


def expected_drop(frame: can.Message) -> str:
    """The drop reason of a frame that is not the loop's (the codec checks error, remote, extended, then ID)."""
    return "error_frame" if frame.is_error_frame else "remote" if frame.is_remote_frame else \
        "extended" if frame.is_extended_id else "unknown_id"


# foreign traffic that avoids the loop's IDs: other 11-bit IDs (data or remote), any 29-bit ID (a separate
# ID space). No error frames: more than Supervision.max_bus_errors of them is a safe stop by design.
foreign_frames = st.one_of(
    st.builds(message, st.integers(0, 0x7FF).filter(lambda a: a not in LOOP_IDS), payloads),
    st.builds(lambda a, d: message(a, d, remote=True), st.integers(0, 0x7FF).filter(lambda a: a not in LOOP_IDS),
              payloads),
    st.builds(lambda a, d: message(a, d, extended=True), st.integers(0, 0x1FFFFFFF), payloads),
)


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(palette=st.lists(foreign_frames, min_size=1, max_size=40), per_cycle=st.integers(2, 6))
@example(palette=[message(12558, b"\x00\x00\x01\x0b\x0e\xee", extended=True)], per_cycle=6)  # a 98 % bus
def test_a_flood_of_foreign_frames_is_dropped_frame_for_frame_and_the_balance_holds(palette: list[can.Message],
                                                                                     per_cycle: int):
    injected: Counter[str] = Counter()

    def inject(k: int, t: float) -> list[can.Message]:
        out = [palette[(k * per_cycle + j) % len(palette)] for j in range(per_cycle)]
        injected.update(expected_drop(m) for m in out)
        return out

    res = run_sim(P, cached_design("default"), SimConfig(duration=3.0, theta0=0.2, inject=inject))
    s, f = res.summary, res.summary["frames"]
    assert s["balanced"], s["reason"]
    assert sum(injected.values()) == per_cycle * s["cycles"]  # 2-6 kframes/s on top of the loop's 2.2 kframes/s
    # six long 29-bit frames a ms fill the bus to 98 %: an encoder sample then waits behind them past the next
    # deadline now and then, and the controller's innovation gate may hold back the odd late one (its own
    # check, counted apart); every foreign frame is dropped as what it is
    dropped = dict(f["controller"]["dropped"])
    gated = dropped.pop("innovation_gate", 0)
    assert dropped == dict(injected)
    assert gated <= 0.01 * s["cycles"], gated
    assert f["rig"]["dropped"] == dict(injected)
    assert f["controller"]["received"]["EncoderSample"] == f["rig"]["sent"]["EncoderSample"]
    assert res.rig.driver.trips == 0


# -- configuration -------------------------------------------------------------------------------------------
def toml_value(v: object) -> str:
    """One TOML value (bool, int, float with nan/inf, string, array, inline table)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string, but for lone surrogates (then invalid TOML: also a case)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)  # pragma: no cover


def toml_document(top: dict[str, object], tables: dict[str, dict[str, object]]) -> str:
    lines = [f"{json.dumps(k)} = {toml_value(v)}" for k, v in top.items()]
    for name, body in tables.items():
        lines.append(f"[{json.dumps(name)}]")
        lines += [f"{json.dumps(k)} = {toml_value(v)}" for k, v in body.items()]
    return "\n".join(lines) + "\n"


scalars = st.one_of(st.booleans(), st.integers(-(2**63), 2**63 - 1), st.integers(-3, 3),
                    st.floats(allow_nan=True, allow_infinity=True), st.floats(-10, 10), st.text(max_size=12),
                    st.sampled_from(["default", "seed-001", "seed-000", "voltage", "force"]))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=5), inner,
                                                                                           max_size=3), max_leaves=8)
field_names = sorted({f for cls in params.SECTIONS.values() for f in cls.__dataclass_fields__})
section_names = st.one_of(st.sampled_from(sorted(params.SECTIONS)), st.text(max_size=8))
tables = st.dictionaries(section_names, st.dictionaries(st.one_of(st.sampled_from(field_names), st.text(max_size=8)),
                                                        values, max_size=6), max_size=4)
tops = st.dictionaries(st.sampled_from(["name", "base", "extra"]), values, max_size=3)


def load_or_params_error(path: Path) -> params.RigParams | None:
    """params.load(path): the parameters, or None for a ParamsError; anything else fails the test."""
    try:
        p = params.load(path)
    except ParamsError as err:
        assert str(err)
        event("ParamsError")
        return None
    event("loaded")
    assert params.validate(p) is p
    return p


@FUZZ
@given(top=tops, body=tables)
def test_random_parameter_tables_load_or_raise_a_params_error(tmp_path_factory: pytest.TempPathFactory,
                                                              top: dict[str, object],
                                                              body: dict[str, dict[str, object]]):
    path = tmp_path_factory.mktemp("toml") / "p.toml"
    path.write_text(toml_document(top, body), encoding="utf-8", errors="surrogatepass")
    load_or_params_error(path)


@FUZZ
@given(section=st.sampled_from(sorted(params.SECTIONS)), data=st.data())
def test_one_known_key_with_a_random_value_loads_or_names_the_key(tmp_path_factory: pytest.TempPathFactory,
                                                                  section: str, data: st.DataObject):
    key = data.draw(st.sampled_from(sorted(params.SECTIONS[section].__dataclass_fields__)))
    value = data.draw(st.one_of(values, st.floats(0.001, 5.0), st.integers(-1, 5),
                                st.lists(st.floats(0, 100), min_size=4, max_size=4)))
    path = tmp_path_factory.mktemp("toml") / "p.toml"
    path.write_text(toml_document({}, {section: {key: value}}), encoding="utf-8", errors="surrogatepass")
    try:
        p = params.load(path)
    except ParamsError as err:
        event("ParamsError")
        assert key in str(err) or "not valid TOML" in str(err) or "limits." in str(err), str(err)
    else:
        event("loaded")
        stored = getattr(getattr(p, section), key)
        assert stored == (tuple(value) if isinstance(value, list) else value)


@FUZZ
@given(st.one_of(st.binary(max_size=200), st.text(max_size=200).map(lambda s: s.encode("utf-8", "surrogatepass"))))
def test_random_bytes_as_a_parameter_file_load_or_raise_a_params_error(tmp_path_factory: pytest.TempPathFactory,
                                                                       raw: bytes):
    path = tmp_path_factory.mktemp("raw") / "p.toml"
    path.write_bytes(raw)
    load_or_params_error(path)


@FUZZ
@given(st.lists(st.one_of(st.text(max_size=30),
                          st.builds(lambda s, k, v: f"{s}.{k}={v}", section_names, st.sampled_from(field_names),
                                    st.one_of(st.text(max_size=10), values.map(toml_value)))), max_size=3))
def test_random_overrides_apply_or_raise_a_params_error(items: list[str]):
    try:
        params.override(P, items)
    except ParamsError as err:
        assert str(err)


# -- fault specs ----------------------------------------------------------------------------------------------
fault_names = st.one_of(st.sampled_from(sorted(FAULTS)), st.text(max_size=10))
fault_keys = st.one_of(st.sampled_from(sorted({k for d, _ in FAULTS.values() for k in d} | set(COMMON) | {"at"})),
                       st.text(max_size=6))
fault_values = st.one_of(st.text(max_size=8), st.integers(-5, 50).map(str), st.floats().map(repr),
                         st.sampled_from(["0x10", "break", "keep", "pend", "cart", "inf", "nan", "-0", "1e3"]))


@st.composite
def plausible_specs(draw: st.DrawFn) -> str:
    """A spec of a catalogued fault with its own keys and mostly small numbers: many of these parse."""
    name = draw(st.sampled_from(sorted(FAULTS)))
    keys = st.sampled_from(sorted({*FAULTS[name][0], *COMMON, "at"}))
    small = st.one_of(st.sampled_from(["0", "0.1", "0.5", "1", "2", "3", "keep", "break", "cart", "pend", "0x10"]),
                      fault_values)
    kv = draw(st.dictionaries(keys, small, max_size=3))
    return name + (":" + ",".join(f"{k}={v}" for k, v in kv.items()) if kv else "")


specs = st.one_of(
    plausible_specs(),
    st.text(max_size=40),
    st.builds(lambda n, kv: n + (":" + ",".join(f"{k}={v}" for k, v in kv) if kv else ""), fault_names,
              st.lists(st.tuples(fault_keys, fault_values), max_size=4)),
)


@FUZZ
@given(specs)
def test_a_random_fault_spec_parses_to_a_sane_fault_or_raises_a_params_error(spec: str):
    try:
        f = parse_fault(spec)
    except ParamsError as err:
        assert str(err)
        event("ParamsError")
        return
    event("parsed")
    assert f.name in FAULTS and math.isfinite(f.start) and f.start >= 0 and f.duration > 0
    assert set(f.params) <= set(FAULTS[f.name][0])
    if "rate" in f.params:
        assert 0.0 <= f.params["rate"] <= 1.0


@settings(max_examples=80, deadline=None)
@given(specs)
def test_a_fault_that_parses_runs_in_the_rig_without_raising(spec: str):
    try:
        f = parse_fault(spec)
    except ParamsError:
        return
    assume(all(abs(int(v)) <= 50 for k, v in f.params.items() if k in ("per_cycle", "cycles", "burst")))
    bus = open_bus(BusOptions.virtual(f"fuzz-{uuid.uuid4().hex[:12]}"))
    try:
        clock = [0.0]
        fio = FaultyIO(FrameIO(bus), [f], now=lambda: clock[0], codec=CODEC)
        for k in range(20):
            clock[0] = f.start + k * 1e-3
            fio.send(*CODEC.encode(EncoderSample(k, -k, k)))
            fio.on_period()
            fio.recv(0.0)
    finally:
        bus.shutdown()


# -- command lines ----------------------------------------------------------------------------------------------
LONG = "p" * 300  # longer than a file name may be (NAME_MAX 255)


@pytest.mark.parametrize("argv", [
    ["hil.cli.main"],
    ["hil.cli.main", "frobnicate"],
    ["hil.cli.main", "sim", "--duration", "-1"],
    ["hil.cli.main", "sim", "--duration", "nan"],
    ["hil.cli.main", "sim", "--theta0", "abc"],
    ["hil.cli.main", "sim", "--fault", "warp-drive"],
    ["hil.cli.main", "sim", "--fault", "drop-encoder:rate=2"],
    ["hil.cli.main", "sim", "--fault", "drop-encoder:rate"],
    ["hil.cli.main", "sim", "--faults", "{bad_toml}"],
    ["hil.cli.main", "sim", "--faults", "/nonexistent/s.toml"],
    ["hil.cli.main", "sim", "--params", "/nonexistent/p.toml"],
    ["hil.cli.main", "sim", "--params", "{bad_toml}"],
    ["hil.cli.main", "sim", "--params", "{binary}"],
    ["hil.cli.main", "sim", "--set", "cartpole.M=-1"],
    ["hil.cli.main", "sim", "--set", "nonsense"],
    ["hil.cli.main", "sim", "--set", "cartpole.q=[1,2"],
    ["hil.cli.main", "design", "--q", "1,2,3"],
    ["hil.cli.main", "faults", "--seed", "x"],
    pytest.param(["hil.cli.main", "sim", "--params", LONG], id="hil-params-name-too-long"),
    ["firmware_sim.cli", "-i", "virtual", "-c", "x", "--fault", "warp-drive"],
    ["firmware_sim.cli", "-i", "virtual", "-c", "x", "--faults", "{bad_toml}"],
    ["firmware_sim.cli", "-i", "virtual", "-c", "x", "--params", "nosuch"],
    ["firmware_sim.cli", "-i", "virtual", "-c", "x", "--set", "driver.v_limit=0"],
    ["firmware_sim.cli", "-i", "virtual", "-c", "x", "--duration", "0"],
    ["firmware_sim.cli", "-i", "virtual", "-c", "x", "--bus-kwargs", "=1"],
    ["firmware_sim.cli", "-i", "no-such-interface", "-c", "x"],
    ["firmware_sim.cli", "-i", "virtual", "-c", "x", "--cpu", "a"],
    ["firmware_sim.cli", "-i", "virtual", "-c", "x", "--fifo", "0"],
    ["hil.cli", "bench", "--fifo", "0"],
    pytest.param(["firmware_sim.cli", "-i", "virtual", "-c", "x", "--params", LONG],
                 id="firmware-sim-params-name-too-long"),
])
def test_a_malformed_command_line_exits_2_with_a_clear_error_and_no_traceback(tmp_path: Path, argv: list[str]):
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[[fault]\nname = ", encoding="utf-8")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)))
    args = [a.format(bad_toml=bad_toml, binary=binary) for a in argv]
    if args[0] == "firmware_sim.cli" and "--duration" not in args:
        args += ["--duration", "1"]  # should the error not come, the rig must not run forever
    res = subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr
    assert "error" in res.stderr
