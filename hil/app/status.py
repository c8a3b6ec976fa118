"""Status lines on a stream that may go away (a closed terminal gives EIO, a closed pipe EPIPE)."""

from __future__ import annotations

from typing import IO


def write_line(stream: IO[str], text: str) -> bool:
    """Write ``text`` and flush; False (nothing raised) when the stream has failed: the work goes on
    without its status lines."""
    try:
        stream.write(text)
        stream.flush()
    except (OSError, ValueError):
        return False
    return True
