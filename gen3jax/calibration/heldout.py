"""The held-out check of a calibration: torque prediction error per joint, calibrated against the URDF model."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from gen3jax.calibration import fit as fit_model
from gen3jax.calibration import regressor as regressor_model
from gen3jax.model.types import Model

__all__ = ["TorqueReport", "report"]


class TorqueReport(NamedTuple):
    """RMS of measured minus predicted joint torque on a held-out motion."""

    rms_calibrated: np.ndarray
    """With the fitted dynamics, drive and sensor model [N m], (7,)."""
    rms_urdf: np.ndarray
    """With the URDF inertials, no friction or armature, unit scale and the best constant offset per joint
    (the run's mean residual, what a start-up zeroing gives at best) [N m], (7,)."""
    noise_std: float
    """The sensor noise the fit assumed [N m]: the floor a perfect model reaches."""
    n_samples: int
    """Samples compared."""


def report(model: Model, fit: fit_model.DynamicsFit, t, q, qd, tau, *, noise_std: float = fit_model.NOISE_STD,
           qdd_cutoff_hz: float = 5.0) -> TorqueReport:
    """Torque prediction error per joint on a held-out run (not the one fitted).

    Args:
      model: the URDF model (kinematics, the tool as the run carried it, the baseline's inertials).
      fit: the calibration's :class:`~gen3jax.calibration.fit.DynamicsFit`.
      t [s] (T,), q [rad], qd [rad/s], tau [N m] (T, 7): the logged run, as for ``fit_dynamics``
        (qdd from the same filtered differences).
    """
    t, q, qd, tau = fit_model.check_data(t, q, qd, tau)
    qdd = fit_model.estimate_acceleration(t, qd, qdd_cutoff_hz)
    rms_fit = np.sqrt(np.mean((fit_model.predict_torque(model, fit, q, qd, qdd) - tau) ** 2, axis=0))
    Y, tau_tool = regressor_model.regressor(model, q, qd, qdd)
    residual = tau - (np.einsum("tjp,p->tj", Y, regressor_model.standard_parameters(model).ravel()) + tau_tool)
    rms_urdf = np.std(residual, axis=0)  # the best constant offset removed
    return TorqueReport(rms_fit, rms_urdf, float(noise_std), int(t.size))
