"""Where torch runs: the device a request names, and the CPU thread count while it runs.

Every stage that runs torch (the simulator, training, evaluation) goes through these two, so
``--device auto`` means the same everywhere: CUDA when torch sees a GPU, else the CPU.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch

from bcsac.errors import RequestError

THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""When one of these is set, :func:`cpu_threads` leaves torch's CPU thread count alone."""


def check_device(device: str) -> str:
    """``device`` if torch can use it (``auto``: cuda when a GPU is present, else cpu);
    :class:`~bcsac.errors.RequestError` for an unknown one or CUDA without a GPU."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        kind = torch.device(device).type
    except RuntimeError as exc:
        raise RequestError(f"unknown device {device!r}; use cpu or cuda") from exc
    if kind == "cuda" and not torch.cuda.is_available():
        raise RequestError(
            f"device {device!r} asked for, but torch sees no CUDA GPU "
            f"(torch {torch.__version__}, CUDA build {torch.version.cuda}); use cpu"
        )
    if kind not in ("cpu", "cuda"):
        raise RequestError(f"unsupported device {device!r}; use cpu or cuda")
    return device


@contextlib.contextmanager
def cpu_threads(device: str, threads: int | None = None) -> Iterator[int]:
    """Run torch's CPU ops with ``threads`` threads while inside (restored after).

    Default on the CPU: 1 thread, unless OMP_NUM_THREADS or MKL_NUM_THREADS is set. The simulator
    steps many small tensors, where extra threads cost more in handoffs than they give (and on a
    busy machine much more): see docs/simulator.md.
    """
    before = torch.get_num_threads()
    wanted = threads
    if (
        wanted is None
        and torch.device(device).type == "cpu"
        and not any(v in os.environ for v in THREAD_ENV)
    ):
        wanted = 1
    if wanted is not None and wanted < 1:
        raise RequestError(f"threads must be at least 1, not {wanted}")
    if wanted is not None:
        torch.set_num_threads(wanted)
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
