"""ONNX Runtime, imported with its telemetry off.

Since 1.29 the Linux and macOS wheels of onnxruntime collect usage telemetry (1DS): the import
writes a device id and an event database under `~/.cache/Microsoft/DeveloperTools/.onnxruntime/`
and a file `$TMPDIR/.ses`, and sessions log events meant for Microsoft's collector. No session
option stops it, and `onnxruntime.disable_telemetry_events()` comes too late (the files are made
at import): only `ORT_DISABLE_TELEMETRY=1` in the environment before the first import does. So
every import of onnxruntime in keyregion goes through here; a value the user set is kept.
"""

from __future__ import annotations

import os
from types import ModuleType


def onnxruntime() -> ModuleType:
    """`import onnxruntime`, telemetry off unless ORT_DISABLE_TELEMETRY says otherwise (raises ImportError)."""
    os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
    import onnxruntime

    return onnxruntime
