"""The table of bad inputs per command and what each gives, from the rows of tests/test_inputs.py.

``python3 tools/bad_inputs_table.py > bad-inputs.md`` runs every row as a user would (a subprocess, in a
scratch directory ``TMP``, with the rows' input files in ``INPUTS``, made as the test makes them) and prints
the command, its exit code and the last line it wrote to stderr.
"""

from __future__ import annotations

import shlex
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.test_inputs import BAD_INPUTS, input_files, run


def main() -> int:
    print("| command | exit | what it says |\n|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp, tempfile.TemporaryDirectory() as inputs:
        files = input_files(Path(inputs))  # the design and telemetry files the rows name, as the test makes them
        for argv, _ in BAD_INPUTS:
            args = tuple(a.replace("{tmp}", tmp) for a in argv)
            for key, path in files.items():
                args = tuple(a.replace(key, path) for a in args)
            res = run(args, Path(tmp))
            first = (res.stderr.strip().splitlines() or ["(nothing)"])[-1].replace("|", "\\|").replace(tmp, "TMP")
            first = first.replace(inputs, "INPUTS")
            cmd = " ".join(shlex.quote(a) for a in args).replace("-m hil.cli", "hil").replace(
                "-m firmware_sim.cli", "firmware-sim").replace(tmp, "TMP").replace(inputs, "INPUTS").replace("|", "\\|")
            print(f"| `{cmd}` | {res.returncode} | {first} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
