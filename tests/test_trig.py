"""The float32 polynomial atan2 / sin / cos against numpy's float64 functions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fowljax.core._trig import atan2, sin_cos


def test_atan2_float32_within_5e7_rad_over_twelve_decades():
    rng = np.random.default_rng(0)
    y, x = (rng.standard_normal(200_000) * 10.0 ** rng.uniform(-6, 6, 200_000)
            for _ in range(2))
    y32, x32 = y.astype(np.float32), x.astype(np.float32)
    got = np.asarray(jax.jit(atan2)(y32, x32), np.float64)
    ref = np.arctan2(y32.astype(np.float64), x32.astype(np.float64))
    assert np.abs(got - ref).max() < 5e-7


@pytest.mark.parametrize("y, x", [(0.0, -1.0), (-0.0, -1.0), (0.0, 0.0), (-0.0, 0.0),
                                  (0.0, -0.0), (-0.0, -0.0), (2.0, 0.0), (-2.0, 0.0),
                                  (1.0, 1.0), (-1.0, -1.0), (1.0, -1e-30)])
def test_atan2_float32_signed_zeros_and_axes_as_numpy(y, x):
    got = float(atan2(jnp.float32(y), jnp.float32(x)))
    ref = float(np.arctan2(np.float32(y), np.float32(x)))
    assert got == pytest.approx(ref, abs=3e-7)
    assert np.signbit(got) == np.signbit(ref)


def test_sin_cos_float32_within_3e7_up_to_100_rad():
    t = np.random.default_rng(1).uniform(-100, 100, 200_000).astype(np.float32)
    s, c = jax.jit(sin_cos)(t)
    ref = t.astype(np.float64)
    assert np.abs(np.asarray(s, np.float64) - np.sin(ref)).max() < 3e-7
    assert np.abs(np.asarray(c, np.float64) - np.cos(ref)).max() < 3e-7


def test_gradients_float32_match_the_closed_forms():
    y, x = jnp.float32(0.3), jnp.float32(-0.7)
    gy, gx = jax.grad(atan2, (0, 1))(y, x)
    r2 = 0.3**2 + 0.7**2
    assert float(gy) == pytest.approx(-0.7 / r2, rel=1e-5)
    assert float(gx) == pytest.approx(-0.3 / r2, rel=1e-5)
    assert float(jax.grad(lambda a: sin_cos(a)[0])(jnp.float32(2.0))) == pytest.approx(
        np.cos(2.0), abs=1e-6)
    assert float(jax.grad(lambda a: sin_cos(a)[1])(jnp.float32(-4.0))) == pytest.approx(
        -np.sin(-4.0), abs=1e-6)


def test_float64_is_numpy_exactly():
    with jax.enable_x64(True):
        t = jnp.linspace(-7.0, 7.0, 1001, dtype=jnp.float64)
        s, c = sin_cos(t)
        np.testing.assert_array_equal(np.asarray(s), np.asarray(jnp.sin(t)))
        np.testing.assert_array_equal(np.asarray(c), np.asarray(jnp.cos(t)))
        np.testing.assert_array_equal(np.asarray(atan2(t, t[::-1])),
                                      np.asarray(jnp.arctan2(t, t[::-1])))
