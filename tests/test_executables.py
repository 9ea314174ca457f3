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
executables.use_folder(sys.argv[1])
f = jax.jit(lambda x: jnp.cumsum(jnp.cos(x)) * 3.0)
x = np.linspace(0.0, 2.0, 50)
print(repr(float(executables.compiled(f, (x,), "test.script")(x)[-1])))
"""


def test_a_new_process_loads_what_another_stored(tmp_path):
    def run():
        proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)],
                              capture_output=True, text=True, check=True)
        return float(proc.stdout.strip())

    first = run()
    (path,) = tmp_path.glob("*.xla")
    stamp = path.stat().st_mtime_ns
    second = run()
    assert path.stat().st_mtime_ns == stamp  # loaded, not stored again
    assert first == second
    np.testing.assert_allclose(first, 3.0 * np.cos(np.linspace(0.0, 2.0, 50)).sum(),
                               rtol=1e-6)
