"""Whether the compiled kernels of :mod:`firmware_sim._accel` are used, and why not when they are not.

They are built at install when a C compiler is there (``pip install`` compiles ``_accel.pyx``); without one
the install goes on and the same arithmetic runs in Python. ``HIL_ACCEL=0`` in the environment turns them off
(for comparisons); ``HIL_ACCEL=1`` makes their absence an error instead of a quiet fallback.
"""

from __future__ import annotations

import os
from types import ModuleType


def _load() -> tuple[ModuleType | None, str]:
    wanted = os.environ.get("HIL_ACCEL", "").strip()
    if wanted == "0":
        return None, "off (HIL_ACCEL=0)"
    try:
        from firmware_sim import _accel
    except ImportError as exc:
        if wanted == "1":
            raise ImportError(f"HIL_ACCEL=1 but the compiled kernels are not built: {exc}") from exc
        return None, f"not built ({exc}); reinstall with a C compiler (pip install .) to build them"
    return _accel, "compiled"


kernels, status = _load()
