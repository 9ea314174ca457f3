"""Compiled programs kept on disk between runs (host side).

JAX's persistent compilation cache skips XLA's compilation in a new process, but not the
tracing and lowering before it (seconds for the batched SAI fit). This store keeps the
compiled executable itself (:mod:`jax.experimental.serialize_executable`), found again by a
key of what the program depends on: the caller's description of its static settings, the
shapes, dtypes and shardings of its arguments, fowljax's source
(:func:`~fowljax.versions.code_fingerprint`, which includes the library versions), the 64-bit
mode and the devices. Off until :func:`use_folder` names a folder (the command line does);
a program that cannot be stored or loaded is compiled as usual.
"""

from __future__ import annotations

import hashlib
import pickle
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from .io.files import write_bytes_atomic
from .versions import code_fingerprint

__all__ = ["use_folder", "compiled"]

_folder: Path | None = None


def use_folder(folder: str | Path | None) -> None:
    """Store executables in ``folder`` (created when needed); ``None``: store nothing."""
    global _folder
    _folder = None if folder is None else Path(folder)


def _describe(x: Any) -> str:
    sharding = getattr(x, "sharding", None)
    return f"{np.shape(x)}:{np.result_type(x).str}:{sharding}"


def _key(key: str, args: tuple) -> str:
    devices = [(d.platform, d.device_kind) for d in jax.devices()]
    leaves, tree = jax.tree.flatten(args)
    text = "\n".join([key, code_fingerprint(), str(bool(jax.config.jax_enable_x64)),
                      repr(devices), str(tree), *map(_describe, leaves)])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def compiled(jitted: Callable, args: tuple, key: str) -> Callable:
    """``jitted.lower(*args).compile()``, or the same executable loaded from the folder of
    :func:`use_folder` when it was stored under ``key`` (which must name every static
    setting ``jitted`` closes over) for arguments like ``args``. A loaded executable that
    fails to run is removed and compiled anew (the call blocks until its results are
    ready)."""
    if _folder is None:
        return jitted.lower(*args).compile()
    from jax.experimental import serialize_executable as se

    path = _folder / f"{_key(key, args)}.xla"
    try:
        payload, in_tree, out_tree = pickle.loads(path.read_bytes())
        loaded = se.deserialize_and_load(payload, in_tree, out_tree)
    except Exception:  # absent, from another build, or unreadable: compile it anew
        return _compile_and_store(jitted, args, path)

    def run(*call_args):
        try:
            return jax.block_until_ready(loaded(*call_args))
        except jax.errors.JaxRuntimeError:
            path.unlink(missing_ok=True)
            return _compile_and_store(jitted, args, path)(*call_args)

    return run


def _compile_and_store(jitted: Callable, args: tuple, path: Path) -> Callable:
    """Compiled here, not taken from JAX's compilation cache (off for this compilation): an
    executable loaded from that cache serialises without parts of its code."""
    from jax.experimental import serialize_executable as se
    from jax.experimental.compilation_cache import compilation_cache

    cache_on = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    compilation_cache.reset_cache()  # the cache reads the setting once, at its first use
    try:
        program = jitted.lower(*args).compile()
    finally:
        jax.config.update("jax_enable_compilation_cache", cache_on)
        compilation_cache.reset_cache()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(path, pickle.dumps(se.serialize(program)))
    except Exception:  # a backend that cannot serialise, or a read-only folder
        pass
    return program
