"""The compiled kernels (firmware_sim/_accel.pyx) are built, and they compute what the Python code computes,
bit for bit: the plant's frictionless advance, its step in stick/slip modes and a data frame's bit count."""

from __future__ import annotations

import dataclasses
import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim import accel, bus_timing
from firmware_sim.plant import Plant, PlantState

from .conftest import cached_design
from .test_plant_physics import rig

needs_kernels = pytest.mark.skipif(os.environ.get("HIL_ACCEL") == "0", reason="turned off by HIL_ACCEL=0")


@needs_kernels
def test_the_compiled_kernels_are_built_and_used():
    assert accel.kernels is not None, f"firmware_sim._accel: {accel.status}"
    assert bus_timing.data_frame_bits is accel.kernels.data_frame_bits
    assert isinstance(Plant(rig())._free_run, accel.kernels.FreeRun)
    assert isinstance(Plant(rig())._step, accel.kernels.Step)


def python_plant(*args, **kwargs) -> Plant:
    """A Plant built while the kernels are switched off: its free run is the generated Python one."""
    with pytest.MonkeyPatch.context() as m:
        m.setattr(accel, "kernels", None)
        return Plant(*args, **kwargs)


@needs_kernels
@settings(max_examples=200, deadline=None)
@given(th=st.floats(-3.5, 3.5), w=st.floats(-30.0, 30.0), x=st.floats(-0.39, 0.39), v=st.floats(-3.0, 3.0),
       i=st.floats(-5.0, 5.0), voltage=st.floats(-24.0, 24.0), disturbance=st.floats(-5.0, 5.0),
       dt=st.floats(1e-6, 5e-3), inductance=st.sampled_from([0.0, 180e-6, 2e-3]), limit=st.sampled_from([0.0, 2.0]),
       damping=st.sampled_from([0.0, 0.002]), mass=st.floats(0.05, 0.3))
def test_the_compiled_free_run_is_the_generated_python_one_bit_for_bit(th, w, x, v, i, voltage, disturbance, dt,
                                                                        inductance, limit, damping, mass):
    """Same state, same substeps left, the same flags, whichever the plant (inductive or quasi-static, with a
    current limit or none) and including runs that reach an end stop."""
    p = rig(f"cartpole.pivot_damping={damping}", f"cartpole.m={mass}", f"driver.current_limit={limit}",
            L=inductance)
    compiled, python = Plant(p, theta0=th, x0=x), python_plant(p, theta0=th, x0=x)
    assert isinstance(compiled._free_run, accel.kernels.FreeRun)
    assert not isinstance(python._free_run, accel.kernels.FreeRun)
    for pl in (compiled, python):
        pl.s.theta_dot, pl.s.x_dot, pl.s.current = w, v, i
    for _ in range(5):
        got = compiled._free_run(compiled.s, dt, voltage, disturbance)
        want = python._free_run(python.s, dt, voltage, disturbance)
        assert got == want
        assert dataclasses.astuple(compiled.s) == dataclasses.astuple(python.s)
        if got >= 0:  # at an end stop: the general substeps take over from here
            break
    for h, factors in compiled._phi_cache.items():  # the electrical factors it computed are the plant's
        assert factors == python._phis(h)


@needs_kernels
@settings(max_examples=300, deadline=None)
@given(th=st.floats(-7.0, 7.0), w=st.floats(-50.0, 50.0), x=st.floats(-0.3, 0.3), v=st.floats(-3.0, 3.0),
       i=st.floats(-5.0, 5.0), voltage=st.floats(-24.0, 24.0), disturbance=st.floats(-5.0, 5.0),
       h=st.floats(1e-7, 2e-3), cart=st.sampled_from([-1, 0, 1]), pivot=st.sampled_from([-1, 0, 1]),
       inductance=st.sampled_from([0.0, 180e-6]), limit=st.sampled_from([0.0, 2.0]))
def test_the_compiled_step_in_stick_slip_modes_is_the_python_one_bit_for_bit(th, w, x, v, i, voltage, disturbance, h,
                                                                             cart, pivot, inductance, limit):
    """The step a rig with dry friction takes (and retakes for each event it locates), in every mode."""
    p = rig("cartpole.coulomb=0.4", "cartpole.stiction=0.6", "cartpole.pivot_damping=0.002",
            "cartpole.pivot_coulomb=0.001", f"driver.current_limit={limit}", L=inductance)
    pl = Plant(p)
    assert isinstance(pl._step, accel.kernels.Step)
    y, modes = (th, w, x, v, i), (cart, pivot)
    assert pl._step(y, h, voltage, disturbance, modes) == pl._step_py(y, h, voltage, disturbance, modes)


@needs_kernels
@pytest.mark.parametrize("dt", [0.0, -1e-3, float("nan"), float("inf")])
def test_the_compiled_free_run_treats_odd_steps_as_python_does(dt):
    compiled, python = Plant(rig()), python_plant(rig())
    outcomes = []
    for pl in (compiled, python):
        s = PlantState(**dataclasses.asdict(pl.s))
        try:
            outcomes.append((pl._free_run(s, dt, 1.0, 0.0), dataclasses.astuple(s)))
        except (ValueError, OverflowError) as exc:
            outcomes.append((type(exc), dataclasses.astuple(s)))
    assert outcomes[0] == outcomes[1]


@needs_kernels
@given(arb=st.one_of(st.integers(0, 0x7FF), st.integers(0, 2**40)), data=st.binary(min_size=0, max_size=12),
       kind=st.sampled_from([bytes, bytearray]))
def test_the_compiled_bit_count_is_the_python_one(arb, data, kind):
    payload = kind(data)
    assert accel.kernels.data_frame_bits(arb, payload) == bus_timing.python_data_frame_bits(arb, data)
    if len(data) <= 8:
        assert accel.kernels.data_frame_bits(arb, payload) == bus_timing.frame_bits(arb, data)


@needs_kernels
@pytest.mark.parametrize("rig_sets", [(), ("cartpole.coulomb=0.4", "cartpole.stiction=0.6",
                                           "cartpole.pivot_coulomb=0.001")], ids=["frictionless", "dry friction"])
def test_a_lockstep_run_is_the_same_with_and_without_the_kernels(monkeypatch, rig_sets):
    """The whole loop: telemetry and the trajectory's truth equal to the last digit (the compute timings aside)."""
    from hil.app.sim import SimConfig, run_sim
    from hil.params import load, override

    p = load("default")
    cfg = SimConfig(duration=1.5, theta0=0.15, seed=3, disturbance=0.3, rig_params=override(p, list(rig_sets)))
    fast = run_sim(p, cached_design("default"), cfg).node.telemetry
    with monkeypatch.context() as m:
        m.setattr(accel, "kernels", None)
        m.setattr(bus_timing, "data_frame_bits", bus_timing.python_data_frame_bits)
        slow = run_sim(p, cached_design("default"), cfg).node.telemetry
    assert fast.truth == slow.truth
    assert [r[:10] for r in fast.rows] == [r[:10] for r in slow.rows]
