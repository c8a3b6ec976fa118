"""The motor driver firmware: re-arm, watchdog, counter checks, clamp, end stops, latched faults."""

from __future__ import annotations

from firmware_sim.driver import MotorDriver
from hil.params import Driver
from hil.protocol import MotorCommand


def armed_driver() -> MotorDriver:
    d = MotorDriver(Driver(v_limit=10.0, watchdog=0.05))
    d.on_command(MotorCommand(0.0, False, 0), now=0.0)
    return d


def test_powers_up_disabled_and_needs_an_enable_0_first():
    d = MotorDriver(Driver())
    assert d.on_command(MotorCommand(5.0, True, 0), now=0.0) == "ok"
    assert d.output() == 0.0 and not d.enabled
    d.on_command(MotorCommand(0.0, False, 1), now=0.001)
    d.on_command(MotorCommand(5.0, True, 2), now=0.002)
    assert d.output() == 5.0


def test_voltage_is_clamped_and_flagged():
    d = armed_driver()
    d.on_command(MotorCommand(25.0, True, 1), now=0.001)
    assert d.output() == 10.0 and d.clamped


def test_watchdog_drives_zero_and_stays_off_until_re_armed():
    d = armed_driver()
    d.on_command(MotorCommand(3.0, True, 1), now=0.001)
    d.tick(0.04)
    assert d.output() == 3.0
    d.tick(0.052)
    assert d.output() == 0.0 and d.watchdog_tripped and d.trips == 1
    d.on_command(MotorCommand(3.0, True, 2), now=0.06)  # enable alone does not restart it
    assert d.output() == 0.0
    d.on_command(MotorCommand(0.0, False, 3), now=0.061)
    d.on_command(MotorCommand(3.0, True, 4), now=0.062)
    assert d.output() == 3.0 and not d.watchdog_tripped


def test_repeated_or_jumping_counters_are_rejected():
    d = armed_driver()
    assert d.on_command(MotorCommand(1.0, True, 1), now=0.001) == "ok"
    assert d.on_command(MotorCommand(9.0, True, 1), now=0.002) == "bad_counter_repeat"
    assert d.on_command(MotorCommand(9.0, True, 9), now=0.003) == "bad_counter_jump"
    assert d.output() == 1.0 and d.rejected == 2
    assert d.on_command(MotorCommand(2.0, True, 10), now=0.004) == "ok"  # resynchronised after the jump


def test_rejected_frames_do_not_feed_the_watchdog():
    d = armed_driver()
    d.on_command(MotorCommand(1.0, True, 1), now=0.001)
    for k in range(100):
        d.on_command(MotorCommand(1.0, True, 1), now=0.002 + k * 0.001)  # repeats
        d.on_rejected_frame()
    d.tick(0.06)
    assert d.output() == 0.0 and d.watchdog_tripped


def test_no_drive_into_an_end_stop():
    d = armed_driver()
    d.on_command(MotorCommand(4.0, True, 1), now=0.001)
    assert d.output(at_stop=+1) == 0.0
    assert d.output(at_stop=-1) == 4.0


def test_a_fault_latches_until_re_armed():
    d = armed_driver()
    d.on_command(MotorCommand(4.0, True, 1), now=0.001)
    d.fault()
    d.on_command(MotorCommand(4.0, True, 2), now=0.002)
    assert d.output() == 0.0 and d.fault_latched
    d.on_command(MotorCommand(0.0, False, 3), now=0.003)
    assert not d.fault_latched
