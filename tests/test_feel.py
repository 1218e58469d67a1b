"""The feel benchmark's figures and target table on synthetic data (no simulation: the benchmark is a command)."""

import math

import numpy as np
import pytest

from gen3jax.bench import feel
from gen3jax.runtime import metrics


def test_band_rms_of_a_sine_and_of_a_ramp():
    # A 5 Hz wave of amplitude a has RMS a / sqrt(2), all of it inside 0.5-20 Hz (an integer number of
    # periods: no leakage; a cosine about the window's centre: nothing of it in the trend); a straight
    # ramp has nothing left after the detrend.
    fs, t = 1000.0, np.arange(2000) / 1000.0
    x = np.stack([3.0 * np.cos(2 * np.pi * 5 * (t - t.mean())), np.zeros_like(t), 0.2 * t], axis=1)
    assert metrics.band_rms_N(x, fs, metrics.feel_band_hz(1000.0)) == pytest.approx(3.0 / math.sqrt(2), rel=1e-9)
    assert metrics.band_rms_N(x, fs, (8.0, 20.0)) < 1e-9
    assert metrics.feel_band_hz(40.0) == (0.5, 10.0)


def test_ripple_growth_release_and_anisotropy():
    t = np.arange(1000) / 1000.0
    creep = np.stack([2.0 - 0.5 * t, 0 * t, 0 * t], axis=1)  # a hand settling: a trend, no ripple
    assert metrics.force_ripple_N(creep) < 1e-9
    ringing = creep + np.stack([0 * t, 1.5 * np.cos(2 * np.pi * 6 * (t - t.mean())), 0 * t], axis=1)  # no trend
    assert metrics.force_ripple_N(ringing) == pytest.approx(1.5, rel=1e-3)
    growing = np.stack([np.sin(2 * np.pi * 6 * t) * np.exp(3 * t), 0 * t, 0 * t], axis=1)
    assert metrics.oscillation_growth(growing, 1000.0, (0.5, 20.0)) > 3.0
    assert metrics.oscillation_growth(ringing, 1000.0, (0.5, 20.0)) == pytest.approx(1.0, rel=0.05)
    p = np.zeros((100, 3))
    p[60:, 0] = 0.002
    assert metrics.release_motion_m(p, 50, 100) == pytest.approx(0.002)
    assert metrics.time_to_stop_s(p, 1e-3, 50) == pytest.approx(0.010)
    assert metrics.anisotropy([10.0, 12.0, 15.0]) == pytest.approx(1.5)
    assert math.isnan(metrics.anisotropy([10.0]))


def test_targets_pass_and_fail_on_synthetic_rows():
    def row(name, rate, k, peak, **extra):
        return {"name": name, "group": "matrix", "kind": "pull", "rate_hz": rate, "hand_k": k,
                "hand_d": feel.HAND_DAMPING, "peak_force_N": peak, "ripple_N": 0.5, "growth": 0.3,
                "release_motion_m": 2e-4, "limit_violations": 0, "stop_reason": None, **extra}

    good = [row(f"{a}_1000_1000Hz", 1000.0, 1000.0, p) for a, p in zip("xyz", (10.0, 11.0, 12.0), strict=True)]
    table = {t["name"]: t for t in feel.targets(good)}
    assert all(t["passed"] in (True, None) for t in table.values())
    bad = good[:2] + [row("z_1000_1000Hz", 1000.0, 1000.0, 20.0, ripple_N=5.0)]
    failed = {t["name"] for t in feel.targets(bad) if t["passed"] is False}
    assert any(n.startswith("peak force") for n in failed) and any(n.startswith("anisotropy") for n in failed)
    assert any(n.startswith("force ripple") for n in failed)


def test_phase_margin_falls_with_a_stiffer_hand_and_a_slower_loop():
    soft = feel.phase_margin_deg(0.2, 25.0, 1000.0, 200.0, 10.0, 20.0, 200.0, 0.025)
    stiff = feel.phase_margin_deg(0.2, 25.0, 1000.0, 5000.0, 10.0, 20.0, 200.0, 0.025)
    slow = feel.phase_margin_deg(0.2, 25.0, 40.0, 200.0, 10.0, 20.0, 200.0, 0.025)
    assert soft > 30.0 and stiff < 0.0 and slow < soft


def test_the_matrix_covers_the_issue():
    names = {s.name for s in feel.scenarios()}
    for rate in ("1000Hz", "40Hz"):
        for axis in feel.DIRECTIONS:
            for k in feel.HAND_STIFFNESS:
                assert f"{axis}_{k:g}_{rate}" in names
        for special in ("fast_x", "jerk_y", "near_j4_limit", "near_j6_limit", "wrist_singular"):
            assert f"{special}_{rate}" in names
    assert {"identified_tool_still_1000Hz", "offsets_still_1000Hz"} <= names
    assert len(feel.scenarios(quick=True)) == 8
