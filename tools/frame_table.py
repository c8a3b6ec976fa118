#!/usr/bin/env python3
"""Print the frame table of the protocol from the DBC (Markdown): ``python3 tools/frame_table.py``."""

from __future__ import annotations

from hil.protocol import default_codec


def main() -> None:
    db = default_codec().db
    print("| ID | message | sender | period | signals (bit start:length, scale, unit) |")
    print("|---|---|---|---|---|")
    for m in sorted(db.messages, key=lambda m: m.frame_id):
        sigs = ", ".join(
            f"{s.name} {s.start}:{s.length}{' signed' if s.is_signed else ''}"
            f"{f' x{s.scale:g}' if s.scale != 1 else ''}{f' {s.unit}' if s.unit else ''}"
            for s in m.signals
        )
        print(f"| 0x{m.frame_id:03X} | {m.name} | {', '.join(m.senders)} | {m.cycle_time} ms | {sigs} |")


if __name__ == "__main__":
    main()
