"""Result codes of the core's solvers: failure is a value, raised (with the specimen's name)
by the host-side pipeline, never inside ``jit``."""

from __future__ import annotations

import enum

import jax.numpy as jnp
import optimistix as optx
from jax import Array

__all__ = ["RESULTS", "result_of_optimistix"]


class RESULTS(enum.IntEnum):
    """Outcome of a solve; ``RESULTS(code).message`` says it in words."""

    successful = 0
    max_steps_reached = 1
    nonfinite = 2
    degenerate_input = 3
    solver_failed = 4

    @property
    def message(self) -> str:
        return {
            RESULTS.successful: "converged: the stop rule was met",
            RESULTS.max_steps_reached: "did not converge within the step limit",
            RESULTS.nonfinite: "stopped: a NaN or infinite value appeared",
            RESULTS.degenerate_input: "not run: the model has no extent or non-finite points",
            RESULTS.solver_failed: "stopped: the solver failed (it diverged, or a linear "
                                   "solve was singular)",
        }[self]


def result_of_optimistix(result) -> Array:
    """Our :class:`RESULTS` code of an ``optimistix.RESULTS``: success, a step limit (the
    nonlinear solver's or a linear solve's) and a non-finite value keep their meaning; any
    other failure (divergence, a singular or broken-down linear solve) is
    ``solver_failed``."""
    ours = jnp.asarray(int(RESULTS.solver_failed))
    for theirs, code in ((optx.RESULTS.successful, RESULTS.successful),
                         (optx.RESULTS.nonlinear_max_steps_reached, RESULTS.max_steps_reached),
                         (optx.RESULTS.max_steps_reached, RESULTS.max_steps_reached),
                         (optx.RESULTS.nonfinite, RESULTS.nonfinite)):
        ours = jnp.where(result == theirs, int(code), ours)
    return ours
