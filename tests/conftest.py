"""Test setup: JAX on the CPU in float64, the real data folder (its tests skip where it is
missing, and fail instead with ``FOWLJAX_REQUIRE_DATA=1``, as ``.ci/run`` sets), and one
compilation cache for the whole test run, in a fresh folder: the pytest-xdist workers and
the ``fowljax`` processes the tests start share it (unless a test names its own), so a
computation one test compiled loads in the others; the user's own cache is never read."""

import os
import shutil
import tempfile

os.environ["JAX_PLATFORMS"] = "cpu"

import jax  # noqa: E402
import pytest  # noqa: E402

from fowljax.config import data_dir as _data_dir  # noqa: E402

jax.config.update("jax_enable_x64", True)


def pytest_configure(config):
    if hasattr(config, "workerinput"):  # an xdist worker: the controller's folder
        folder = config.workerinput["fowljax_compilation_cache"]
    else:
        folder = config.fowljax_compilation_cache = tempfile.mkdtemp(
            prefix="fowljax-test-cache-")
    os.environ["FOWLJAX_CACHE_DIR"] = folder
    jax.config.update("jax_compilation_cache_dir", folder)


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node):  # pytest-xdist, in the controller, for each worker
    node.workerinput["fowljax_compilation_cache"] = node.config.fowljax_compilation_cache


def pytest_unconfigure(config):
    shutil.rmtree(getattr(config, "fowljax_compilation_cache", ""), ignore_errors=True)


@pytest.fixture(scope="session")
def data_dir():
    """The real data (``$FOWLJAX_DATA``, default ``../shared/data`` beside the checkout)."""
    path = _data_dir()
    if not (path / "finch-skulls").is_dir():
        message = f"real data not found at {path}; set FOWLJAX_DATA to the shared data folder"
        if os.environ.get("FOWLJAX_REQUIRE_DATA") == "1":  # CI: a missing folder fails
            pytest.fail(message + " (FOWLJAX_REQUIRE_DATA=1)", pytrace=False)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def builtin():
    """The built-in cohort (24 phantom skulls, generated once per test session)."""
    from fowljax.data.phantom import builtin_cohort

    return builtin_cohort()


@pytest.fixture(scope="session")
def builtin_profiles(builtin):
    """Cross-section results (fowljax.section.stage.profile_specimens, thesis settings) of the
    built-in cohort, each skull in its random pose; computed once per test session."""
    from fowljax.config import load_settings
    from fowljax.section.stage import profile_specimens

    return profile_specimens([(s.name, s.mesh) for s in builtin], load_settings().section)
