"""Threads per stage, chosen in one place.

A 2-core companion computer is rarely idle. A stage that splits small numpy products over two
BLAS threads waits, at every call, for whichever thread the scheduler has parked, so with one
core busy elsewhere the per-frame algebra (re-identification, pose, SAHI's merging) ran 10×
slower than on one thread (kr-locate 300 ft under load: match 33 → 2.6 ms a frame, 2.0 → 3.1
frames/s), and torch's small per-frame operations (CarNet's peak decoding, tensor conversions)
likewise. So the per-frame loops run BLAS and torch on one thread; the two big networks keep
their own ONNX Runtime pools, which hand out work without spinning, and an engine that wants
torch's threads asks for them around its own call (LightGlue, `matchers/lightglue.py`):

- the encoder's backbone: `ENCODER` threads (`encoders/runtime.py`), the heaviest stage;
- the built-in detector: `DETECTOR` thread (`detection/builtin.py`): a second was only ~1.25×
  faster on an idle machine and 2× slower with a core busy.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

ENCODER = 2
DETECTOR = 1
PER_FRAME = 1


@contextmanager
def per_frame_threads() -> Iterator[None]:
    """BLAS and torch on `PER_FRAME` threads while a per-frame loop runs (the process's settings come back after)."""
    import torch
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    torch.set_num_threads(PER_FRAME)
    try:
        with threadpool_limits(limits=PER_FRAME, user_api="blas"):
            yield
    finally:
        torch.set_num_threads(before)
