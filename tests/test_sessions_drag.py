"""gen3jax.sessions.drag: the default mode, the torque-path refusal, and the per-run feel figures.

The feel figures are checked on synthetic logs whose answers are known in closed form (no simulation);
one short closed-loop run checks that the default session is the Cartesian admittance and reports them.
"""

import math

import numpy as np
import pytest

from gen3jax.runtime.log import RunLog
from gen3jax.sessions import drag

FS = 1000.0


def synthetic_log(*, grip_s=3.0, total_s=5.0, ripple_n=0.0, creep_m_s=0.0, force_n=4.0, hand_nan=False):
    """A 1 kHz drag log: gripped for ``grip_s`` with a constant force ``force_n`` along x plus a 5 Hz ripple of
    amplitude ``ripple_n`` along y (a cosine), then released; the tool creeps at ``creep_m_s`` along z after the
    release."""
    t = np.arange(round(total_s * FS)) / FS
    attached = (t < grip_s).astype(float)
    force = np.zeros((len(t), 3))
    force[:, 0] = force_n
    force[:, 1] = ripple_n * np.cos(2 * np.pi * 5.0 * t)  # even about the hold window's centre: no linear trend
    force[attached == 0] = 0.0
    tool = np.zeros((len(t), 3))
    tool[:, 2] = creep_m_s * np.clip(t - grip_s, 0.0, None)
    if hand_nan:  # the real arm: no hand force, no grip flag
        force[:], attached[:] = np.nan, np.nan
    return RunLog({"t": t, "hand_attached": attached, "hand_force": force, "tool_position": tool},
                  {"period_s": 1.0 / FS})


def test_cartesian_is_the_default_mode_of_the_sessions():
    assert drag.DEFAULT_MODE == "cartesian" and drag.MODES[0] == "cartesian"
    import inspect

    for fn in (drag.simulate_drag, drag.guide):
        assert inspect.signature(fn).parameters["mode"].default == "cartesian"
        assert inspect.signature(fn).parameters["backend"].default == "auto"


@pytest.mark.parametrize("mode, kortex_mode, expected", [
    ("cartesian", None, "velocity"), ("paper", "high_level", "velocity"),
    ("cartesian", "low_level_velocity", "velocity"), ("admittance", "low_level_torque", "torque"),
])
def test_controller_output_of_each_path(mode, kortex_mode, expected):
    assert drag.controller_output(mode, kortex_mode) == expected


@pytest.mark.parametrize("mode", ["cartesian", "paper"])
def test_a_velocity_mode_is_refused_on_the_torque_path_in_one_line(mode):
    with pytest.raises(ValueError, match=f"--mode {mode} commands joint speeds") as err:
        drag.controller_output(mode, "low_level_torque")
    assert "\n" not in str(err.value) and "--mode admittance" in str(err.value)


def test_feel_figures_of_a_quiet_hold_and_release():
    creep = 4e-4  # m/s: 2 mm over the 5 s watch, but the run has 2 s of it
    f = drag.feel_figures(synthetic_log(ripple_n=0.0, creep_m_s=creep))
    assert f["mean_force_N"] == pytest.approx(4.0, rel=1e-12)
    assert f["ripple_N"] == pytest.approx(0.0, abs=1e-9)  # a constant force has no ripple
    assert f["band_rms_N"] == pytest.approx(0.0, abs=1e-9)
    assert f["release_watch_s"] == pytest.approx(1.999, abs=1e-9)  # the run ends 2 s after the release
    assert f["release_motion_m"] == pytest.approx(creep * 1.999, rel=1e-9)


def test_feel_figures_see_a_ripple_while_held():
    f = drag.feel_figures(synthetic_log(ripple_n=1.5))
    # the 1 s window holds 5 whole periods: the ripple's peak is its amplitude (1 %: the window's centre lies half
    # a sample off the cosine's symmetry, a small fitted trend), its band RMS amplitude / sqrt(2) (5 Hz lies
    # inside feel_band_hz(1000) = 0.5-20 Hz)
    assert f["ripple_N"] == pytest.approx(1.5, rel=1e-2)
    assert f["band_rms_N"] == pytest.approx(1.5 / math.sqrt(2.0), rel=2e-2)
    assert f["growth"] == pytest.approx(1.0, rel=0.1)  # steady: neither half larger
    assert f["release_motion_m"] == 0.0


def test_feel_figures_are_nan_where_there_is_nothing_to_measure():
    never_released = drag.feel_figures(synthetic_log(grip_s=10.0))
    assert math.isnan(never_released["release_motion_m"]) and math.isnan(never_released["release_watch_s"])
    assert math.isfinite(never_released["ripple_N"])
    short_grip = drag.feel_figures(synthetic_log(grip_s=0.5))
    assert math.isnan(short_grip["ripple_N"]) and math.isfinite(short_grip["release_motion_m"])
    real_arm = drag.feel_figures(synthetic_log(hand_nan=True))
    assert set(real_arm) == set(drag.FEEL_KEYS) and all(math.isnan(v) for v in real_arm.values())


def test_the_default_session_runs_the_cartesian_law_and_reports_the_feel_figures():
    """1.2 s of the push path on the simulated arm (XLA: the native backend has its own tests)."""
    result, summary = drag.simulate_drag(hand="push", duration_s=1.2, backend="xla")
    assert result.stop_reason is None and result.log.meta["mode"] == "cartesian"
    assert result.log.meta["backend"] == "xla"
    assert set(drag.REQUIRED_KEYS) | set(drag.FEEL_KEYS) <= set(summary)
    assert summary["limit_violations"] == 0
    assert 0.0 < summary["mean_force_N"] < 30.0  # the push path's hand is gripping and pressing


def test_a_gains_file_is_used_only_at_the_control_rates_it_records(model, tmp_path):
    from gen3jax.control.cartesian import default_cartesian_gains
    from gen3jax.control.gains import GainsRateError, save_gains

    path = tmp_path / "tuned.json"
    save_gains(path, default_cartesian_gains(model, 1e-3), {"control_rates_hz": [1000.0]})
    assert type(drag.drag_gains(model, "cartesian", path, 1e-3)).__name__ == "CartesianGains"
    with pytest.raises(GainsRateError, match=r"tuned at 1000 Hz, not at the control rate 40 Hz"):
        drag.drag_gains(model, "cartesian", path, 1.0 / 40.0)
    unrecorded = tmp_path / "any_rate.json"
    save_gains(unrecorded, default_cartesian_gains(model, 1e-3), {})
    drag.drag_gains(model, "cartesian", unrecorded, 1.0 / 40.0)  # no rate recorded: used at any rate
