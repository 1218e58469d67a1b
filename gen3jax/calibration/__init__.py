"""Calibration of the twin to a real arm (issue 24): the excitation, the regressor and the dynamics fit.

Layer 4b: imports only ``types``, ``units``, ``files``, ``model``, ``kinematics`` and ``dynamics``.
"""

from gen3jax.calibration.excitation import (
    Excitation,
    ExcitationError,
    check_excitation,
    condition_number,
    design_excitation,
    excitation_trajectory,
)
from gen3jax.calibration.file import (
    Calibration,
    CalibrationFileError,
    calibrated_model,
    read_calibration,
    twin_options,
    write_calibration,
)
from gen3jax.calibration.fit import (
    CalibrationDataError,
    DynamicsFit,
    fit_dynamics,
    model_with_fit,
    normalized_parameters,
    parameter_names,
    predict_torque,
)
from gen3jax.calibration.heldout import TorqueReport, report
from gen3jax.calibration.inertial import log_cholesky_from_pseudo, pseudo_from_log_cholesky
from gen3jax.calibration.servo import (
    ServoFit,
    ServoFitError,
    fit_servo,
    fit_stiffness,
    predict_speed,
    release_motion,
    servo_deflection,
    servo_gains,
    servo_steps,
    step_response,
    stiffness_seen,
)

__all__ = [
    "Calibration",
    "CalibrationDataError",
    "CalibrationFileError",
    "DynamicsFit",
    "Excitation",
    "ExcitationError",
    "ServoFit",
    "ServoFitError",
    "TorqueReport",
    "calibrated_model",
    "check_excitation",
    "condition_number",
    "design_excitation",
    "excitation_trajectory",
    "fit_dynamics",
    "fit_servo",
    "fit_stiffness",
    "log_cholesky_from_pseudo",
    "model_with_fit",
    "normalized_parameters",
    "parameter_names",
    "predict_speed",
    "predict_torque",
    "pseudo_from_log_cholesky",
    "read_calibration",
    "release_motion",
    "report",
    "servo_deflection",
    "servo_gains",
    "servo_steps",
    "step_response",
    "stiffness_seen",
    "twin_options",
    "write_calibration",
]
