"""Compiled programs kept on disk (``fowljax.executables``): found again by the same key and
arguments, in this process and in a new one; a changed key, shape or dtype, or an unreadable
file, compiles anew; the results are those of the jitted function."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fowljax import executables


@pytest.fixture
def folder(tmp_path):
    executables.use_folder(tmp_path)
    yield tmp_path
    executables.use_folder(None)


def _fn(x, y):
    return jnp.sin(x) @ y + 1.0


def test_a_program_is_stored_once_and_loaded_with_the_same_results(folder):
    f = jax.jit(_fn)
    x, y = np.linspace(0, 1, 12).reshape(3, 4), np.ones((4, 2))
    first = executables.compiled(f, (x, y), "test.fn")
    files = sorted(folder.glob("*.xla"))
    assert len(files) == 1
    again = executables.compiled(f, (x, y), "test.fn")
    assert sorted(folder.glob("*.xla")) == files
    ref = np.sin(x) @ y + 1.0
    np.testing.assert_allclose(np.asarray(first(x, y)), ref, rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(again(x, y)), np.asarray(first(x, y)))
    # another key, shape or dtype is another program
    executables.compiled(f, (x, y), "test.other")
    executables.compiled(f, (x[:2], y), "test.fn")
    executables.compiled(f, (x.astype(np.float32), y), "test.fn")
    assert len(list(folder.glob("*.xla"))) == 4


def test_an_unreadable_file_is_compiled_anew(folder):
    f = jax.jit(_fn)
    x, y = np.ones((2, 3)), np.ones((3, 1))
    executables.compiled(f, (x, y), "test.fn")
    (path,) = folder.glob("*.xla")
    path.write_bytes(b"not a program")
    got = executables.compiled(f, (x, y), "test.fn")
    np.testing.assert_allclose(np.asarray(got(x, y)), np.sin(x) @ y + 1.0, rtol=1e-12)
    assert path.read_bytes() != b"not a program"  # stored again


def test_without_a_folder_nothing_is_written(tmp_path):
    executables.use_folder(None)
    got = executables.compiled(jax.jit(_fn), (np.ones((2, 2)), np.ones((2, 2))), "test.fn")
    np.testing.assert_allclose(np.asarray(got(np.ones((2, 2)), np.ones((2, 2)))),
                               2 * np.sin(1.0) + 1.0)
    assert not list(tmp_path.iterdir())


SCRIPT = """
import sys, jax, jax.numpy as jnp, numpy as np
from fowljax import executables
jax.config.update("jax_compilation_cache_dir", sys.argv[1] + "/jax")
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
executables.use_folder(sys.argv[1] + "/executables")

def f(x, y):
    z = jnp.broadcast_to(x[:, None], (x.shape[0], 64)) * y
    return jax.lax.fori_loop(0, 10, lambda i, a: jnp.sin(a) + a @ y[:, None] * y / 64, z).sum()

x, y = np.linspace(0.0, 1.0, 500), np.linspace(1.0, 2.0, 64)
g = jax.jit(f)
if sys.argv[2] == "broken":  # what the store would hold from a program JAX's cache loaded
    import pickle
    from jax.experimental import serialize_executable as se
    path = executables._folder / (executables._key("test.script", (x, y)) + ".xla")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(se.serialize(g.lower(x, y).compile())))
    sys.exit()
run = g if sys.argv[2] == "plain" else executables.compiled(g, (x, y), "test.script")
print(repr(float(run(x, y))))
"""


def test_a_new_process_loads_what_another_stored(tmp_path):
    """Also when JAX's compilation cache held the program already: what is stored is
    compiled anew (an executable from that cache serialises without parts of its code,
    and fails when run; such a file is replaced)."""
    def run(mode):
        proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), mode],
                              capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        return float(proc.stdout) if proc.stdout.strip() else None

    plain = run("plain")  # fills JAX's compilation cache
    stored = run("exe")
    (path,) = (tmp_path / "executables").glob("*.xla")
    stamp = path.stat().st_mtime_ns
    loaded = run("exe")
    assert path.stat().st_mtime_ns == stamp  # loaded, not stored again
    assert plain == stored == loaded
    x, y = np.linspace(0.0, 1.0, 500), np.linspace(1.0, 2.0, 64)
    z = x[:, None] * y
    for _ in range(10):
        z = np.sin(z) + z @ y[:, None] * y / 64
    np.testing.assert_allclose(loaded, z.sum(), rtol=1e-6)
    # an executable that loads but does not run is replaced
    run("broken")
    broken = path.read_bytes()
    assert run("exe") == plain and path.read_bytes() != broken
    assert run("exe") == plain
