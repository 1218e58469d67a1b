"""The loop's bound on the external-torque estimate (gen3jax.runtime.checks): what a hand can give at the pose.

The levers are checked against an independent reference, the flange's linear Jacobian (autodiff of the tool pose):
for a revolute joint its column j has the length of the flange's distance from axis j, so every lever is at least
that (plus the link radius) and joint 7's, whose only point beyond it is the flange, is exactly that.
"""

import numpy as np
import pytest

from gen3jax import kinematics
from gen3jax.model import gen3, pose
from gen3jax.runtime.checks import (
    HAND_FORCE_N,
    HAND_MOMENT_NM,
    LINK_RADIUS_M,
    Plausibility,
    hand_levers,
    hand_torque_bound,
)
from gen3jax.types import Feedback

MODEL = gen3()


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(MODEL.q_lower), np.asarray(MODEL.q_upper)
    lo, hi = np.maximum(lo, -np.pi), np.minimum(hi, np.pi)
    return [rng.uniform(lo, hi) for _ in range(n)]


@pytest.mark.parametrize("q", [pose("home"), pose("retract"), *random_poses(4)], ids=lambda q: "q")
def test_the_levers_reach_at_least_the_flange_through_the_jacobian(q):
    levers = hand_levers(MODEL, q)
    J_v = np.asarray(kinematics.tool_jacobian(MODEL, q))[:3]
    flange = np.linalg.norm(J_v, axis=0)  # the flange's distance from each axis [m]
    assert np.all(levers >= flange + LINK_RADIUS_M - 1e-9), (levers, flange)
    assert levers[6] == pytest.approx(flange[6] + LINK_RADIUS_M, abs=1e-9), "joint 7: only the flange lies beyond"
    # no lever beyond the arm's reach from the shoulder (1.2 m: Gen3's links end to end, with the radius)
    assert np.all(levers < 1.3), levers


def test_the_bound_follows_the_pose():
    # joint 1's lever at the candle (arm upright) is its link radius plus the small offsets; at Home it is the reach
    home, candle = hand_torque_bound(MODEL, pose("home")), hand_torque_bound(MODEL, pose("candle"))
    assert candle[0] < 0.5 * home[0], (candle, home)
    assert np.allclose(hand_torque_bound(MODEL, pose("home"), 0.0, 0.0), 0.0)
    assert np.allclose(hand_torque_bound(MODEL, pose("home"), 1.0, 0.0), hand_levers(MODEL, pose("home")))


class Estimate:
    """A controller state with only an external-torque estimate (no zeroing: guiding from the first sample)."""

    def __init__(self, tau_ext):
        self.tau_ext = np.asarray(tau_ext, float)


def checks_at(q, **kwargs):
    checks = Plausibility(MODEL, 1e-3, "velocity", enabled=True, frozen_s=0.05, speed_margin=0.1,
                          max_external_torque=kwargs.get("limit"))
    fb = Feedback(0.0, np.asarray(q, float), np.zeros(7), np.zeros(7))
    assert checks.feedback(fb, np.zeros(7)) is None
    return checks


def test_a_hand_pulling_hard_on_the_wrist_is_plausible_beyond_the_actuator_limit():
    # 12 N m on joint 6 (its actuator holds 9): a 70 N pull on the tool 17 cm from the axis (issue 22's pull into a
    # limit at 10 Hz) is a hand, not a sensor fault
    q = pose("home")
    bound = hand_torque_bound(MODEL, q)
    checks = checks_at(q)
    assert checks.estimate(Estimate([0, 0, 0, 0, 0, 12.0, 0])) is None
    # beyond what 300 N anywhere on the arm gives there: stopped, with the bound in the line
    e = np.zeros(7)
    e[5] = bound[5] + 1.0
    line = checks.estimate(Estimate(e))
    assert line is not None and "implausible external torque: joint 6" in line and f"{bound[5]:.1f} N m" in line, line
    assert f"{HAND_FORCE_N:.0f} N" in line


def test_the_bound_never_falls_below_the_actuator_limit_and_a_fixed_limit_is_kept():
    # at the candle joint 1's hand bound (35 N m) is below its actuator limit (39): the limit stays the floor
    q = pose("candle")
    assert hand_torque_bound(MODEL, q)[0] < float(MODEL.tau_max[0])
    checks = checks_at(q)
    assert checks.estimate(Estimate([38.0, 0, 0, 0, 0, 0, 0])) is None
    assert "joint 1" in checks.estimate(Estimate([40.0, 0, 0, 0, 0, 0, 0]))
    # a fixed limit (LoopConfig.max_external_torque) is used as given, whatever the pose
    fixed = checks_at(pose("home"), limit=5.0)
    assert "beyond 5.0 N m" in fixed.estimate(Estimate([0, 0, 0, 0, 0, 6.0, 0]))
    assert HAND_MOMENT_NM > 0.0
