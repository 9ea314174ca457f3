"""Small numerical helpers whose values and gradients stay finite (the double-where trick)."""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["safe_norm", "safe_div", "safe_sqrt"]


def safe_norm(x, axis=-1, keepdims=False, eps=1e-30):
    """Euclidean norm with a zero (not NaN) gradient at x = 0."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    ok = sq > eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def safe_div(a, b, eps=1e-30):
    """``a / b``, and 0 where ``|b| <= eps``; gradients finite everywhere."""
    ok = jnp.abs(b) > eps
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


def safe_sqrt(x):
    """sqrt(max(x, 0)), with a zero (not infinite) gradient at 0."""
    ok = x > 0.0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)
