"""The phase margin of the linearised Cartesian loop with a hand gripping it, and the lightest feel it allows.

The maths is :mod:`gen3jax.control.stability` (the laws derive their gains per rate from it); here with the
simulated arm's servo lag (:data:`gen3jax.sim.servo.TAU_LAG`). ``gen3jax bench feel`` reports both over its
hands (:func:`gen3jax.bench.feel.margins`, :func:`gen3jax.bench.feel.bounds`).
"""

from __future__ import annotations

from gen3jax.control import stability
from gen3jax.control.stability import phase_margin_deg

__all__ = ["lightest_stable", "phase_margin_deg"]

_phase_margins = stability.phase_margins  # the vectorised margins under their old name (tests/test_feel.py)


def lightest_stable(rate_hz: float, hand_k: float, hand_d: float, cutoff_hz: float, observer_gain: float,
                    margin_deg: float = stability.BOUND_MARGIN_DEG) -> tuple[float, float]:
    """(D [N s/m], M [kg]) of the lightest feel with a phase margin >= ``margin_deg``
    (:func:`gen3jax.control.stability.lightest_stable` with the simulated servo's lag)."""
    from gen3jax.sim import servo

    return stability.lightest_stable(rate_hz, hand_k, hand_d, cutoff_hz, observer_gain, margin_deg, servo.TAU_LAG)
