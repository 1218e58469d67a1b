"""Figures of :mod:`gen3jax.runtime.metrics` that the session tests do not reach: ``summarize`` on the
log of a run stopped at its first cycles (no division by zero), the replay figures on a hand-made
log.

NumPy on hand-made arrays, no simulation: every expected value follows from the construction.
"""

import math

import numpy as np
import pytest

from gen3jax.control import interrupt
from gen3jax.model import gen3
from gen3jax.runtime import metrics
from gen3jax.runtime.log import RunLog

MODEL = gen3()


def _stopped_log(t) -> RunLog:
    """The log of a real-arm run (hand unknown: NaN) at rest, with time stamps ``t``."""
    log = RunLog.empty(len(t), {"period_s": 2e-3, "realtime": True})
    for name in ("q", "qd", "tau", "command", "fault", "tool_position", "cycle_us", "busy_us", "late_us"):
        log.arrays[name][:] = 0.0
    log.arrays["t"][:] = t
    return log


@pytest.mark.parametrize("t", [[], [5.0], [5.0, 5.0], [5.0] * 4, [5.0, 5.002]],
                         ids=["no row", "one row", "two rows, one stamp", "four rows, one stamp", "two rows"])
def test_summarize_a_run_stopped_at_its_first_cycles(t):
    """Stamps that never advanced (a run stopped before the arm's clock ticked) used to divide by zero."""
    s = metrics.summarize(_stopped_log(t), MODEL)
    assert s["n_cycles"] == len(t) and s["overruns"] == 0 and s["overrun_pct"] == 0.0
    assert s["limit_violations"] == 0
    assert s["cycle_max_us"] == 0.0 if t else math.isnan(s["cycle_max_us"])
    assert math.isnan(s["tracking_rms_m"]) and math.isnan(s["peak_force_N"])  # no hand on this backend
    assert s["oscillation_index"] == 0.0 and s["oscillation_signal"] == "qd"  # at rest: nothing oscillates
    assert math.isnan(s["stop_time_s"]) and s["drift_m"] == 0.0


def test_sample_rate_falls_back_on_the_period():
    assert metrics.sample_rate_hz(np.arange(5) * 1e-3, 2e-3) == pytest.approx(1000.0, rel=1e-9)  # the stamps win
    assert metrics.sample_rate_hz([5.0, 5.0, 5.0], 2e-3) == 500.0
    assert metrics.sample_rate_hz([5.0], 2e-3) == 500.0
    assert metrics.sample_rate_hz([], 2e-3) == 500.0


def test_replay_figures_of_a_known_replay():
    """A 1 s recording replayed at half speed after a 0.5 s approach, 10 mrad off on one joint."""
    rec_t = np.linspace(0.0, 1.0, 11)
    rec_q = np.zeros((11, 7))
    rec_q[:, 0] = 0.1 * rec_t  # linear: np.interp reproduces it exactly
    arrays = {"t": rec_t, "rec_t": rec_t, "rec_q": rec_q}
    speed, n, n_approach = 0.5, 300, 50
    log = RunLog.empty(n)
    log.arrays["t"] = 10.0 + 0.01 * np.arange(n)
    log.arrays["mode"] = np.where(np.arange(n) < n_approach, interrupt.RETURN, interrupt.TRACK)
    s = np.where(np.arange(n) < n_approach, np.nan, 0.01 * (np.arange(n) - n_approach))  # replay time [s]
    log.arrays["traj_s"] = s
    q = np.zeros((n, 7))
    q[:, 0] = 0.1 * np.nan_to_num(s) * speed
    q[:, 1] = 0.01
    log.arrays["q"] = q
    m = metrics.replay_metrics(MODEL, log, arrays, {"time_scale": 1.0}, speed)
    assert m["approach_s"] == pytest.approx(0.5, abs=1e-12)
    assert m["replay_s"] == 2.0
    # error 0.01 rad on one joint of seven, every replayed sample: rms = 0.01 / sqrt(7)
    assert m["replay_rms_rad"] == pytest.approx(0.01 / np.sqrt(7), rel=1e-9)
    never = dict(log.arrays, mode=np.full(n, interrupt.RETURN))
    assert math.isnan(metrics.replay_metrics(MODEL, RunLog(never), arrays, {"time_scale": 1.0}, speed)["approach_s"])
