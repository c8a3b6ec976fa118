"""The robustness sweep's search: grid to the first failure, bisection to the resolution; its rig scaling."""

from __future__ import annotations

import pytest

from hil import params
from hil.suites.robustness import AXES, find_edge, markdown, scaled_rig

P = params.load("default")


def counting(threshold: float, *, above_fails: bool = True) -> tuple[list[float], object]:
    """A predicate that holds below (or above) ``threshold`` and records every value it is asked about."""
    calls: list[float] = []

    def holds(v: float) -> bool:
        calls.append(v)
        return v < threshold if above_fails else v > threshold

    return calls, holds


def test_bisection_brackets_the_threshold_on_multiples_of_the_resolution():
    calls, holds = counting(0.637)
    edge = find_edge(holds, (0.1, 0.2, 0.4, 0.8), resolution=0.01)
    assert (edge.last_holding, edge.first_failing) == pytest.approx((0.63, 0.64), abs=1e-12)
    assert edge.evaluations == len(calls) == len(set(calls))  # each value run once
    assert edge.evaluations <= 4 + 6  # the grid, then log2(0.4 / 0.01) bisection steps


def test_a_descending_grid_searches_downwards():
    calls, holds = counting(0.37, above_fails=False)
    edge = find_edge(holds, (0.8, 0.6, 0.4, 0.2, 0.1), resolution=0.02)
    assert (edge.first_failing, edge.last_holding) == pytest.approx((0.36, 0.38), abs=1e-12)
    assert min(calls) >= 0.2  # nothing below the first failing grid point was tried


def test_integer_axes_bisect_on_integers_to_one_step():
    calls, holds = counting(23)
    edge = find_edge(holds, (2, 4, 8, 16, 32, 64), resolution=1, integer=True)
    assert (edge.last_holding, edge.first_failing) == (22, 23)
    assert all(float(v).is_integer() for v in calls)


def test_the_grid_finds_the_first_transition_not_a_later_one():
    # holds below 0.3 and again from 0.5 to 0.7: the edge reported is the one at 0.3
    edge = find_edge(lambda v: v < 0.3 or 0.5 <= v < 0.7, (0.1, 0.2, 0.4, 0.6, 0.8), resolution=0.01)
    assert (edge.last_holding, edge.first_failing) == pytest.approx((0.29, 0.30), abs=1e-12)


def test_holding_everywhere_and_failing_at_once_are_reported_as_such():
    everywhere = find_edge(lambda v: True, (1.0, 2.0, 3.0), resolution=0.1)
    assert (everywhere.last_holding, everywhere.first_failing, everywhere.evaluations) == (3.0, None, 3)
    at_once = find_edge(lambda v: False, (1.0, 2.0, 3.0), resolution=0.1)
    assert (at_once.last_holding, at_once.first_failing, at_once.evaluations) == (None, 1.0, 1)


@pytest.mark.parametrize("grid, resolution", [((), 0.1), ((1.0,), 0.0)])
def test_a_search_without_grid_or_resolution_is_refused(grid, resolution):
    with pytest.raises(ValueError):
        find_edge(lambda v: True, grid, resolution=resolution)


def test_every_axis_starts_its_grid_at_the_required_point_of_issue_5():
    required = {a.kind: a.required for a in AXES if a.kind in ("loss", "delay")}
    assert required == {"loss": 0.10, "delay": 2}
    for a in AXES:
        assert a.grid[0] == a.required and a.resolution > 0
        if a.kind.startswith("scale:"):
            assert a.required == pytest.approx(1.2) or a.required == pytest.approx(0.8)
    assert {a.kind for a in AXES} >= {"scale:m", "scale:M", "scale:l"}


@pytest.mark.parametrize("param, factor, j_factor", [("m", 1.5, 1.5), ("M", 1.5, 1.0), ("l", 0.5, 0.25)])
def test_the_rig_is_scaled_with_its_inertia_following_the_body(param, factor, j_factor):
    cp, scaled = P.cartpole, scaled_rig(P, param, factor).cartpole
    assert getattr(scaled, param) == pytest.approx(getattr(cp, param) * factor)
    inertia = scaled.J  # about the centre of mass [kg m^2]
    assert inertia == pytest.approx(cp.J * j_factor)
    untouched = {"m", "M", "l", "J"} - {param, "J"}
    assert all(getattr(scaled, k) == getattr(cp, k) for k in untouched)


def test_the_table_says_yes_no_and_where_it_broke():
    rows = [
        {"axis": "loss", "unit": "rate", "required": 0.1, "holds_at_required": True, "last_holding": 0.63,
         "first_failing": 0.64, "failure": "safe stop: stale", "resolution": 0.01, "grid": [0.1, 0.9], "runs": 9},
        {"axis": "delay", "unit": "cycles", "required": 2, "holds_at_required": False, "last_holding": None,
         "first_failing": 2, "failure": "safe stop: angle", "resolution": 1, "grid": [2, 4], "runs": 1},
    ]
    text = markdown({"rows": rows})
    assert "| loss | 10 % | yes | 63 % | 64 %: safe stop: stale | 1 % | 9 |" in text
    assert "| delay | 2 cycles (2 ms) | **NO** | - | 2 cycles (2 ms): safe stop: angle | 1 cycle | 1 |" in text
