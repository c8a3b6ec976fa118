"""``hil params``: the printed TOML file loads back to the very parameter set it was printed from."""

from __future__ import annotations

import dataclasses

from hypothesis import given, settings
from hypothesis import strategies as st

from hil import params
from hil.cli.params import UNITS, params_toml

from .test_inputs import HIL, REPO, run


@settings(max_examples=60, deadline=None)
@given(
    st.sampled_from(sorted(params.PRESETS)),
    st.floats(0.05, 5.0),
    st.floats(1e-9, 1e-2),
    st.sampled_from([1, -1]),
    st.integers(1, 14),
)
def test_the_printed_file_loads_back_to_the_same_parameters(tmp_path_factory, preset, mass, per_count, sign, gap):
    p = params.load(
        preset,
        [
            f"cartpole.M={mass!r}",
            f"encoders.cart_m_per_count={per_count!r}",
            f"encoders.cart_sign={sign}",
            f"driver.counter_max_gap={gap}",
        ],
    )
    path = tmp_path_factory.mktemp("params") / "rig.toml"
    path.write_text(params_toml(p))
    assert params.load(str(path)) == p


def test_every_key_of_every_section_is_printed_with_its_unit():
    text = params_toml(params.load("default"))
    for section, cls in params.SECTIONS.items():
        assert f"[{section}]" in text
        for f in dataclasses.fields(cls):
            assert UNITS[section][f.name], f"{section}.{f.name} has no unit"
            assert any(
                line.startswith(f"{f.name} = ") and f"# {UNITS[section][f.name]}" in line for line in text.splitlines()
            ), f"{section}.{f.name}"


def test_hil_params_prints_a_file_that_hil_takes_back(tmp_path):
    out = run((*HIL, "params", "seed-001", "--set", "cartpole.b=0"), REPO)
    assert out.returncode == 0, out.stderr
    (tmp_path / "rig.toml").write_text(out.stdout)
    assert params.load(str(tmp_path / "rig.toml")) == params.load("seed-001", ["cartpole.b=0"])
