"""Float64 for one call: JAX's 64-bit mode switched on for the duration of a function and
back afterwards, so a library call never changes the caller's process-wide precision."""

from __future__ import annotations

import functools

__all__ = ["in_float64"]


def in_float64(fn):
    """``fn`` run with JAX's 64-bit mode on (``jax.enable_x64(True)``, a context of this
    thread) for the call alone; the caller's mode is as it was afterwards."""
    @functools.wraps(fn)
    def in_float64_mode(*args, **kwargs):
        import jax

        with jax.enable_x64(True):
            return fn(*args, **kwargs)
    return in_float64_mode
