"""Test setup: JAX on the CPU in float64, the real data folder, and no compilation cache
for the ``fowljax`` processes the tests start (unless a test names one)."""

import os

os.environ["JAX_PLATFORMS"] = "cpu"
os.environ["FOWLJAX_CACHE_DIR"] = ""

import jax  # noqa: E402
import pytest  # noqa: E402

from fowljax.config import data_dir as _data_dir  # noqa: E402

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def data_dir():
    """The real data (``$FOWLJAX_DATA``, default ``../shared/data`` beside the checkout)."""
    path = _data_dir()
    if not (path / "finch-skulls").is_dir():
        pytest.skip(f"real data not found at {path}; set FOWLJAX_DATA to the shared data folder")
    return path


@pytest.fixture(scope="session")
def builtin():
    """The built-in cohort (24 phantom skulls, generated once per test session)."""
    from fowljax.phantom import builtin_cohort

    return builtin_cohort()


@pytest.fixture(scope="session")
def builtin_profiles(builtin):
    """Cross-section results (fowljax.section.profile_specimens, thesis settings) of the
    built-in cohort, each skull in its random pose; computed once per test session."""
    from fowljax.config import load_settings
    from fowljax.section import profile_specimens

    return profile_specimens([(s.name, s.mesh) for s in builtin], load_settings().section)
