"""The SocketCAN suite (tests/socketcan) is part of every test run: where this kernel has no CAN it runs
inside the throw-away VM of tools/can_vm.py, through tools/run_socketcan_tests.

This test is that delegation. Natively (vcan0 up here) or inside the VM, the suite's own tests are
collected in this same session instead and this one has nothing to do. Under CI a missing VM, kernel
or module is a failure (tools/run_socketcan_tests exits 1, naming it); elsewhere the suite is skipped
with that message.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import SOCKETCAN_DELEGATED as DELEGATED

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.socketcan
@pytest.mark.skipif(not DELEGATED, reason="the SocketCAN tests run natively in this session")
def test_the_socketcan_suite_passes_in_the_can_vm(tmp_path: Path) -> None:
    # The emulated VM pauses processes for up to ~170 ms; the two-process balance at 25 Hz can still be
    # knocked over by a bad streak. One more full session is allowed, and both are reported.
    attempts = []
    for attempt in (1, 2):
        results = tmp_path / f"socketcan-{attempt}"
        proc = subprocess.run([sys.executable, str(ROOT / "tools" / "run_socketcan_tests"), "--results",
                               str(results)], cwd=ROOT, capture_output=True, text=True, timeout=1800)
        tail = (proc.stdout[-6000:] + "\n" + proc.stderr[-4000:]).strip()
        attempts.append(f"attempt {attempt}: exit {proc.returncode}\n{tail}")
        sys.stdout.write(attempts[-1] + "\n")  # shown with -rA / on failure: boot time, test counts, total time
        if proc.returncode == 0:
            break
    assert proc.returncode == 0, "tools/run_socketcan_tests failed:\n" + "\n\n".join(attempts)
    if "SKIPPED:" in proc.stderr:  # outside CI, with no VM and no vcan here: the runner says what is missing
        pytest.skip(proc.stderr.strip().splitlines()[-1])
