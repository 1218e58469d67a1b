"""What a run of the loop returns: its log, the timing of its cycles, why it stopped, the controller's state.

:func:`cycle_stats` reads the timing of the cycles from the log (overruns as
:func:`gen3jax.runtime.metrics.overruns` counts them); :func:`fill_tool_positions` completes the log of a
robot without ground truth with the tool positions of the measured joint angles (forward kinematics).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import numpy as np

from gen3jax import kinematics
from gen3jax.model.types import N_JOINTS, Model
from gen3jax.runtime import metrics
from gen3jax.runtime.log import RunLog


class CycleStats(NamedTuple):
    """Timing of a run's cycles (control compute: read, controller step, command)."""

    median_us: float
    p99_us: float
    max_us: float
    n_cycles: int
    overruns: int
    """Cycles that missed their deadline (:func:`gen3jax.runtime.metrics.overruns`)."""
    overrun_pct: float


class LoopResult(NamedTuple):
    """What a run returns."""

    log: RunLog
    """One row per cycle run (the stopping cycle included)."""
    stats: CycleStats
    stop_reason: str | None
    """Why the run stopped early (watchdog, checks, signal); None when it ran its full duration."""
    stop_cycle: int | None
    """Index of the cycle in which the arm was stopped (None: not stopped early)."""
    state: Any
    """The controller state after the last cycle."""


def cycle_stats(log: RunLog, period_us: float, realtime: bool) -> CycleStats:
    """The timing of the cycles of ``log`` (period ``period_us`` [us]; ``realtime``: a paced run)."""
    a = log.arrays
    n = len(log)
    over = metrics.overruns(a["cycle_us"], a["busy_us"], a["late_us"], period_us, realtime)
    c = a["cycle_us"][np.isfinite(a["cycle_us"])]
    return CycleStats(
        median_us=metrics.cycle_median_us(c),
        p99_us=metrics.cycle_p99_us(c),
        max_us=float(c.max()) if len(c) else math.nan,
        n_cycles=n,
        overruns=over,
        overrun_pct=100.0 * over / n if n else 0.0,
    )


@jax.jit
def _tool_positions(model: Model, q):
    return jax.vmap(lambda x: kinematics.tool_pose(model, x)[1])(q)


def fill_tool_positions(log: RunLog, model: Model) -> None:
    """Tool positions [m] from the logged joint angles, in place, where the backend gave none (an arm of hardware)."""
    tool = log.arrays["tool_position"]
    q = log.arrays["q"]
    missing = ~np.isfinite(tool).all(axis=1) & np.isfinite(q).all(axis=1)
    if missing.any():
        n = len(q)
        rows = max(4096, 1 << max(n - 1, 1).bit_length())  # 4096 or a power of two: few compilations
        padded = np.zeros((rows, N_JOINTS))
        padded[:n] = np.where(np.isfinite(q), q, 0.0)
        tool[missing] = np.asarray(_tool_positions(model, padded))[:n][missing]
