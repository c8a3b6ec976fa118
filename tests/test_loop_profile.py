"""tools/loop_profile.py's perf mode: compiled functions' C names read back, and samples split by stage."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
import loop_profile


@pytest.mark.parametrize(("symbol", "names"), [
    ("__pyx_pw_3hil_4node_6rig_io_12RigInterface_3read", ["hil", "node", "rig_io", "RigInterface", "read"]),
    ("__pyx_pf_3hil_3app_3sim_7run_sim_cycle", ["hil", "app", "sim", "run_sim", "cycle"]),
    ("__pyx_pw_3hil_3app_3sim_12_LockstepBus_7run_until", ["hil", "app", "sim", "_LockstepBus", "run_until"]),
    ("__pyx_pf_3hil_6timing_6runner_run_fixed_rate.constprop.0", ["hil", "timing", "runner", "run_fixed_rate"]),
    ("__pyx_pw_3hil_7control_10controller_10Controller_27_innovation_gate",
     ["hil", "control", "controller", "Controller", "_innovation_gate"]),
    ("__pyx_pw_12firmware_sim_5nodes_11EncoderNode_4tick", ["firmware_sim", "nodes", "EncoderNode", "tick"]),
    ("_PyObject_GenericGetAttrWithDict", None),
])
def test_a_compiled_functions_c_name_gives_its_module_and_qualified_name(symbol: str, names: list[str] | None):
    assert loop_profile.demangle(symbol) == names


def test_a_sample_goes_to_the_stage_of_the_innermost_compiled_function_on_its_stack():
    script = "\n".join([
        "python3 ",
        "\t  1aba11 _PyObject_GenericGetAttrWithDict",
        "\t   21120 __pyx_pw_3hil_7control_10controller_10Controller_29estimate",
        "\t  158cc7 PyObject_VectorcallMethod",
        "\t   19205 __pyx_pw_3hil_4node_12control_node_11ControlNode_3cycle",
        "",
        "python3 ",
        "\t   21120 __pyx_pw_3hil_3app_3sim_12_LockstepBus_7run_until",
        "",
        "python3 ",
        "\t   1111 __pyx_pw_3hil_16_generated_built_7_built1_4decode",
        "\t   2222 __pyx_pw_3hil_8protocol_5codec_5Codec_25classify",
        "",
        "python3 ",
        "\t   3333 _PyEval_EvalFrameDefault",
        "",
    ])
    stages, funcs = loop_profile.perf_split(script)
    assert stages == {"controller": 1, "bus timing": 1, "codec": 1, "other": 1}
    assert funcs["hil.control.controller.Controller.estimate"] == 1
