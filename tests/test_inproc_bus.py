"""hil-inproc, the lean in-process bus: a python-can interface that passes frames FIFO to every other bus on
its channel without deep copies, honours can_filters, waits as recv(timeout) promises and is found by
python-can through the ``can.interface`` entry point the project declares."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib
import uuid
from pathlib import Path

import can
import pytest

from hil.transport import BusOptions, FrameIO, open_bus
from hil.transport.inproc import INTERFACE, InProcessBus

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def channel():
    return f"test-{uuid.uuid4().hex}"


@pytest.fixture
def buses(channel):
    opened: list[InProcessBus] = []

    def bus(**kw) -> InProcessBus:
        b = InProcessBus(channel, **kw)
        opened.append(b)
        return b

    yield bus
    for b in opened:
        b.shutdown()


def frame(arb: int, data: bytes = b"\x01\x02") -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False)


def test_a_frame_sent_is_received_by_the_other_bus_in_order_and_not_by_its_sender(buses):
    tx, rx = buses(), buses()
    for arb in (0x10, 0x11, 0x12):
        tx.send(frame(arb))
    assert [rx.recv(0).arbitration_id for _ in range(3)] == [0x10, 0x11, 0x12]
    assert rx.recv(0) is None
    assert tx.recv(0) is None


def test_the_sender_receives_its_own_frames_only_when_asked(buses):
    tx = buses(receive_own_messages=True)
    tx.send(frame(0x42))
    got = tx.recv(0)
    assert got is not None and got.arbitration_id == 0x42


def test_the_first_receiver_gets_the_sent_object_and_each_further_one_a_copy_of_its_own(buses):
    tx, a, b = buses(), buses(), buses()
    msg = frame(0x20, b"\xaa\xbb")
    before = time.time()
    tx.send(msg)
    got_a, got_b = a.recv(0), b.recv(0)
    assert got_a is msg  # no copy for the first receiver
    assert got_b is not msg and got_b.data is not msg.data
    assert got_b.equals(got_a)
    assert before <= got_a.timestamp <= time.time()
    got_b.timestamp = -1.0  # a receiver re-stamping its frame does not reach the other
    got_b.data[0] = 0
    assert got_a.timestamp >= before and got_a.data[0] == 0xAA


def test_channels_are_separate(channel):
    here, there = InProcessBus(channel), InProcessBus(channel + "-other")
    try:
        here.send(frame(0x1))
        assert there.recv(0) is None
    finally:
        here.shutdown()
        there.shutdown()


def test_can_filters_drop_what_does_not_match_and_a_poll_drains_past_it(buses):
    tx = buses()
    rx = buses(can_filters=[{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}])
    for arb in (0x555, 0x101, 0x556, 0x10F, 0x200):
        tx.send(frame(arb))
    got = []
    while (m := rx.recv(0)) is not None:
        got.append(m.arbitration_id)
    assert got == [0x101, 0x10F]


def test_filters_set_later_apply_to_frames_read_later(buses):
    tx, rx = buses(), buses()
    rx.set_filters([{"can_id": 0x7, "can_mask": 0x7FF}])
    tx.send(frame(0x6))
    tx.send(frame(0x7))
    assert rx.recv(0).arbitration_id == 0x7
    rx.set_filters(None)
    tx.send(frame(0x6))
    assert rx.recv(0).arbitration_id == 0x6


def test_recv_with_a_timeout_returns_none_after_about_that_long(buses):
    rx = buses()
    t0 = time.monotonic()
    assert rx.recv(timeout=0.05) is None
    assert 0.04 <= time.monotonic() - t0 < 2.0


def test_recv_waiting_in_one_thread_gets_a_frame_sent_from_another(buses):
    tx, rx = buses(), buses()
    got: list[can.Message | None] = []
    waiter = threading.Thread(target=lambda: got.append(rx.recv(timeout=10.0)))
    waiter.start()
    time.sleep(0.05)
    tx.send(frame(0x33))
    waiter.join(timeout=10.0)
    assert not waiter.is_alive() and got[0] is not None and got[0].arbitration_id == 0x33


def test_a_filtered_frame_does_not_end_a_wait_early(buses):
    tx, rx = buses(), buses(can_filters=[{"can_id": 0x33, "can_mask": 0x7FF}])
    got: list[can.Message | None] = []
    waiter = threading.Thread(target=lambda: got.append(rx.recv(timeout=10.0)))
    waiter.start()
    tx.send(frame(0x34))
    time.sleep(0.05)
    tx.send(frame(0x33))
    waiter.join(timeout=10.0)
    assert got[0] is not None and got[0].arbitration_id == 0x33


def test_a_bounded_queue_drops_its_oldest_frames_and_never_blocks_the_sender(buses):
    tx, rx = buses(), buses(rx_queue_size=2)
    for arb in (1, 2, 3, 4):
        tx.send(frame(arb))
    assert [rx.recv(0).arbitration_id, rx.recv(0).arbitration_id] == [3, 4]
    assert rx.recv(0) is None


def test_after_shutdown_the_bus_refuses_to_send_and_receive_and_others_no_longer_reach_it(channel):
    a, b = InProcessBus(channel), InProcessBus(channel)
    b.send(frame(0x1))
    a.shutdown()
    a.shutdown()  # twice is fine
    with pytest.raises(can.CanOperationError):
        a.send(frame(0x2))
    with pytest.raises(can.CanOperationError):
        a.recv(0)
    b.send(frame(0x3))  # nobody left to receive: not an error
    b.shutdown()


def test_shutdown_wakes_a_waiting_recv(channel):
    rx = InProcessBus(channel)
    done = threading.Event()
    threading.Thread(target=lambda: (rx.recv(timeout=30.0), done.set()), daemon=True).start()
    time.sleep(0.05)
    rx.shutdown()
    assert done.wait(10.0)


def test_a_negative_queue_size_is_refused(channel):
    with pytest.raises(ValueError, match="rx_queue_size"):
        InProcessBus(channel, rx_queue_size=-1)


def test_framio_on_the_in_process_bus_copies_what_callers_may_reuse(channel):
    ctl = FrameIO(open_bus(BusOptions.in_process(channel)))
    rig = FrameIO(open_bus(BusOptions.in_process(channel)))
    try:
        assert isinstance(ctl.bus, InProcessBus)
        msg = frame(0x50, b"\x05")
        ctl.send_message(msg)
        ctl.send_message(msg)
        first, second = rig.recv(0), rig.recv(0)
        assert first is not msg and second is not msg and first is not second
        assert ctl.send(0x51, b"\x06") and rig.recv(0).arbitration_id == 0x51
    finally:
        ctl.shutdown()
        rig.shutdown()


def test_the_lock_step_sim_uses_the_in_process_bus_and_real_time_keeps_virtual():
    assert BusOptions.simulated("x", lockstep=True).interface == INTERFACE
    assert BusOptions.simulated("x", lockstep=False).interface == "virtual"


def test_python_can_finds_the_bus_through_the_entry_point_the_project_declares(tmp_path):
    """The entry point of pyproject.toml, installed as package metadata, makes can.Bus open this class."""
    entry = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["can.interface"]
    assert entry == {INTERFACE: "hil.transport.inproc:InProcessBus"}
    dist = tmp_path / "hil_inproc_probe-0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: hil-inproc-probe\nVersion: 0\n")
    (dist / "entry_points.txt").write_text("[can.interface]\n" + "".join(f"{k} = {v}\n" for k, v in entry.items()))
    probe = (
        "import can, sys; b = can.Bus(interface='hil-inproc', channel='p', ignore_config=True); "
        "print(type(b).__module__ + '.' + type(b).__name__, 'hil-inproc' in can.VALID_INTERFACES); "
        "b.shutdown()"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
        env={"PYTHONPATH": f"{tmp_path}:{ROOT}", "PATH": "/usr/bin:/bin"},
    )
    assert out.stdout.split() == ["hil.transport.inproc.InProcessBus", "True"]
