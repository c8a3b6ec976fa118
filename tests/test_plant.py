"""The rig's physics: energy, motion direction, end stops, the motor, and encoder quantisation."""

from __future__ import annotations

import dataclasses
import math

import pytest

from firmware_sim.encoder import to_counts, wrap_signed
from firmware_sim.plant import Plant
from hil import params
from hil.node.rig_io import calibrate
from hil.protocol import EncoderSample


def frictionless_free_cart() -> params.RigParams:
    """No friction and a motor that does nothing (no back-EMF): a conservative cart-pole."""
    p = params.override(params.load("default"), ["cartpole.b=0"])
    return dataclasses.replace(p, drive=dataclasses.replace(p.drive, Ke=0.0, Kt=1e-12, L=0.0, rotor_inertia=0.0))


def energy(p: params.RigParams, pl: Plant) -> float:
    cp, s = p.cartpole, pl.s
    vx = s.x_dot + cp.l * math.cos(s.theta) * s.theta_dot
    vy = -cp.l * math.sin(s.theta) * s.theta_dot
    return (0.5 * cp.M * s.x_dot**2 + 0.5 * cp.m * (vx**2 + vy**2) + 0.5 * cp.J * s.theta_dot**2
            + cp.m * cp.g * cp.l * math.cos(s.theta))


def test_energy_is_conserved_without_friction():
    p = frictionless_free_cart()
    pl = Plant(p, theta0=2.5)
    e0 = energy(p, pl)
    pl.advance(1.0, 0.0)
    assert abs(pl.s.x) < 0.4  # still between the stops: no impact
    assert energy(p, pl) == pytest.approx(e0, rel=1e-6)


def test_the_pendulum_falls_away_from_upright_and_the_cart_moves_the_other_way():
    pl = Plant(frictionless_free_cart(), theta0=0.05)
    pl.advance(0.3, 0.0)
    assert pl.s.theta > 0.1
    assert pl.s.x < 0  # momentum: the cart recoils


def test_positive_voltage_pushes_the_cart_to_plus_x_and_tilts_the_pendulum_back():
    pl = Plant(params.load("default"))
    pl.advance(0.1, 5.0)
    assert pl.s.x_dot > 0 and pl.s.theta < 0
    assert pl.s.current > 0


def test_steady_current_follows_ohm_and_back_emf():
    p = params.load("default")
    pl = Plant(p)
    pl.advance(0.01, 2.0)
    expected = (2.0 - p.drive.Ke * p.drive.gear_ratio * pl.s.x_dot / p.drive.pulley_radius) / p.drive.R
    assert pl.s.current == pytest.approx(expected, rel=5e-3)  # L/R = 69 us: it lags i_ss by ~tau only


def test_end_stop_stops_the_cart_dead_and_kicks_the_pendulum():
    p = params.load("default")
    pl = Plant(p, x0=0.3)
    pl.advance(0.5, 10.0)
    assert pl.s.x == pytest.approx(p.track.length / 2)
    assert pl.s.impacts == 1 and pl.s.at_stop == 1
    assert pl.s.x_dot == 0.0
    pl.advance(0.3, -10.0)  # pulling away releases it
    assert pl.s.at_stop == 0 and pl.s.x < p.track.length / 2


def test_start_beyond_the_stops_is_refused():
    with pytest.raises(ValueError, match="end stops"):
        Plant(params.load("default"), x0=0.5)


def test_quantisation_and_calibration_invert_each_other_to_half_a_count():
    enc = params.load("default").encoders
    for x, theta in [(0.0, 0.0), (0.1234, -0.2), (-0.3, 3.0), (1e-6, -1e-4)]:
        cart, pend = to_counts(enc, x, theta)
        th, xm = calibrate(enc, EncoderSample(cart, pend, 0))
        assert abs(xm - x) <= enc.cart_m_per_count / 2 + 1e-12
        assert abs(th - theta) <= enc.pend_rad_per_count / 2 + 1e-12


def test_calibration_signs_and_offsets():
    enc = dataclasses.replace(params.load("default").encoders, cart_sign=-1, pend_sign=-1, pend_offset_rad=math.pi)
    cart, pend = to_counts(enc, 0.05, 0.1)
    assert cart < 0
    th, x = calibrate(enc, EncoderSample(cart, pend, 0))
    assert x == pytest.approx(0.05, abs=enc.cart_m_per_count)
    assert th == pytest.approx(0.1, abs=enc.pend_rad_per_count)


def test_counts_wrap_like_a_24_bit_counter():
    assert wrap_signed(2**23) == -(2**23)
    assert wrap_signed(-(2**23) - 1) == 2**23 - 1
