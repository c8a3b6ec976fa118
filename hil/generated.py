"""Generated source, run: exec'd, or in a compiled copy of the package the same source compiled.

The codec and the steady Kalman filter write their hot functions as Python source when they load (every
constant a literal); :func:`define` runs such a source in a namespace. A compiled copy of the package
(``tools/compiled_copy.py``) also holds ``hil._generated_built``: the sources a standard run generates,
each wrapped in a function of the namespace and compiled. A source found there, to the character, runs
compiled; any other (another DBC, another design) is exec'd as always. With :data:`RECORD_ENV` set to a
file, every source defined is appended to it (one JSON line: the source and the namespace's names); that
is how the copy learns them.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from typing import Any

RECORD_ENV = "HIL_RECORD_GENERATED"

try:
    from hil._generated_built import BUILT  # type: ignore[import-not-found]  # only in a compiled copy
except ImportError:
    BUILT: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {}


def define(source: str, filename: str, namespace: dict[str, Any]) -> dict[str, Any]:
    """Run ``source`` (module-level definitions) in ``namespace`` and return it, holding what it defined:
    the compiled twin of the same source where the copy has one, else ``exec`` (``filename`` names it in
    tracebacks)."""
    record = os.environ.get(RECORD_ENV)
    if record:
        with open(record, "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"source": source, "names": sorted(k for k in namespace if k != "__builtins__")})
                     + "\n")
    built = BUILT.get(source)
    if built is not None:
        namespace.update(built(namespace))
    else:
        exec(compile(source, filename, "exec"), namespace)
    return namespace
