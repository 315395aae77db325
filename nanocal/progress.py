"""Progress reporting without a user interface: a callback passed down the layers.

A long computation takes ``progress: Progress | None`` and calls ``progress(text, fraction)``
with what it is doing and how far it is (0 to 1). The CLI turns the calls into a rich progress
bar; a notebook may pass ``print`` -like functions or nothing.
"""

from __future__ import annotations

from typing import Callable, Optional

Progress = Callable[[str, float], None]

__all__ = ["Progress", "notify", "part", "on_kernel_compile", "kernel_compile_started"]

_COMPILE_NOTICE: list = []  # [callback] set by the user interface; called once, at the first kernel compilation


def notify(progress: Optional[Progress], text: str, fraction: float) -> None:
    """Tell ``progress`` (if any) that ``text`` is under way, ``fraction`` (0..1) of the work done."""
    if progress is not None:
        progress(text, min(max(float(fraction), 0.0), 1.0))


def part(progress: Optional[Progress], start: float, stop: float, prefix: str = "") -> Optional[Progress]:
    """A callback for a sub-task that covers [start, stop] of the parent's work."""
    if progress is None:
        return None

    def sub(text: str, fraction: float) -> None:
        notify(progress, f"{prefix}{text}", start + (stop - start) * min(max(fraction, 0.0), 1.0))

    return sub


def on_kernel_compile(callback: Optional[Callable[[str], None]]) -> None:
    """Ask to be told (once per process) when a compiled kernel is built rather than loaded from the
    on-disk cache: ``callback(kernel name)``, e.g. to say that the first run after an install takes longer.
    None removes it. The library itself says nothing."""
    _COMPILE_NOTICE[:] = [] if callback is None else [callback]


def kernel_compile_started(name: str) -> None:
    """Called by nanocal.sim.kernels when numba starts compiling one of its kernels (a cache miss)."""
    if _COMPILE_NOTICE:
        callback = _COMPILE_NOTICE.pop()
        callback(name)
