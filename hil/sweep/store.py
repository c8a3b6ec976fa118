"""A sweep's rows on disk: a CSV written row by row as runs finish, so an interrupted sweep keeps what
finished and resumes from it.

Cells hold JSON values (numbers, ``true``/``false``, ``null`` as an empty cell, lists and tables for
structured values); a string is written bare unless it would read back as something else, then quoted.
Each row is flushed to the file when it is written.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Any

from hil.errors import HilError


def encode(v: Any) -> str:
    """One cell."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, str):
        if v == "":
            return '""'  # an empty cell is None
        try:
            json.loads(v)
        except ValueError:
            return v
        return json.dumps(v)
    if isinstance(v, (bool, int, float)):
        return json.dumps(v)
    if hasattr(v, "item"):  # numpy scalars
        return encode(v.item())
    return json.dumps(v, separators=(",", ":"), default=str)


def decode(cell: str) -> Any:
    """A cell's value (``None`` for an empty cell)."""
    if cell == "":
        return None
    try:
        return json.loads(cell)
    except ValueError:
        return cell


def read_rows(path: str | Path) -> tuple[tuple[str, ...], list[dict[str, Any]]]:
    """The header and the rows of a sweep file (a torn last line, from a kill mid-write, is left out)."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            text = f.read()
    except OSError as err:
        raise HilError(f"{path}: cannot read: {err}") from None
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]
    reader = csv.reader(lines)
    header = tuple(next(reader, ()))
    rows = []
    for cells in reader:
        if len(cells) != len(header):
            continue
        rows.append({k: decode(c) for k, c in zip(header, cells)})
    return header, rows


class RowWriter:
    """Appends rows to ``path`` under ``columns``; a new file gets the header first.

    With ``resume``, an existing file must have the same header; its rows are kept (``done`` holds
    their run ids) and a torn last line is cut off before appending.
    """

    def __init__(self, path: str | Path, columns: Sequence[str], *, resume: bool = False) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        self.done: dict[str, dict[str, Any]] = {}
        exists = self.path.exists() and self.path.stat().st_size > 0
        if exists and not resume:
            raise HilError(f"{path} exists: give --resume to continue that sweep, or remove the file")
        if exists:
            header, rows = read_rows(self.path)
            if header != self.columns:
                raise HilError(f"{path}: its columns are not this sweep's (another sweep's file?); "
                               f"expected {', '.join(self.columns)}")
            self.done = {str(r["run"]).zfill(6): r for r in rows}
            self._truncate_torn_tail()
        self._f: IO[str] = open(self.path, "a", newline="", encoding="utf-8")  # noqa: SIM115
        self._w = csv.writer(self._f, lineterminator="\n")
        if not exists:
            self._w.writerow(self.columns)
            self._f.flush()

    def _truncate_torn_tail(self) -> None:
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            self.path.write_bytes(data[: data.rfind(b"\n") + 1])

    def write(self, row: dict[str, Any]) -> None:
        """One row, flushed; keys outside the columns are an error (the header is fixed)."""
        extra = set(row) - set(self.columns)
        if extra:
            raise HilError(f"row has columns outside the header: {', '.join(sorted(extra))}")
        self._w.writerow([encode(row.get(c)) for c in self.columns])
        self._f.flush()

    def write_all(self, rows: Iterable[dict[str, Any]]) -> None:
        for r in rows:
            self.write(r)

    def close(self) -> None:
        self._f.close()
