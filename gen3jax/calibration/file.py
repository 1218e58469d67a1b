"""The calibration file: what ``gen3jax calibrate`` measured on one arm, versioned, read strictly.

One JSON object (``files.read_json``: a regular file, bounded, no NaN, no duplicate keys)::

    {"format": "gen3jax.calibration", "format_version": 2, "gen3jax_version": "...", "date": "ISO 8601 UTC",
     "arm": {"robot": "SimArm" | address, "serial": ..., "firmware": ...},
     "dynamics": {field: array, ...},       # calibration.fit.DynamicsFit, arrays as nested lists
     "servo": {field: [7 numbers], ...},    # calibration.servo.ServoFit (version 2: with its stiffness)
     "report": {...}}                        # the held-out figures (calibrate's report), JSON numbers

:func:`read_calibration` checks every field (shape, finiteness, physical range) and names each bad one,
one line each. A version 1 file (before the servo's stiffness was measured) is read without it: the twin
then keeps the plant's servo gains. :func:`calibrated_model` puts the fitted inertials into the model (the
controller's gravity and torque estimate); :func:`twin_options` gives what the simulated arm and the MJX
plant take from it: the servo's lag, its gains where measured and the feedback latency, friction as MuJoCo
``damping`` / ``frictionloss``, the armature, the torque sensors' offsets.
"""

from __future__ import annotations

import datetime
import json
from typing import Any, NamedTuple

import numpy as np

from gen3jax.calibration.servo import ServoFit, feedback_latency, servo_kwargs
from gen3jax.files import is_number, read_json, write_text_atomic
from gen3jax.model.types import check_inertia
from gen3jax.types import N_JOINTS, Gen3jaxError

CALIBRATION_FORMAT = "gen3jax.calibration"
FORMAT_VERSION = 2
READS_VERSIONS = (1, 2)
"""Format versions :func:`read_calibration` reads (1: no servo stiffness)."""
STIFFNESS_FIELDS = ("kv", "ki", "kv_std", "ki_std", "load_nm")
"""The servo fields of version 2, all or none (none: the stiffness was not measured)."""
SHAPES = {"mass": (7,), "L_c": (7, 3), "L_I": (7, 3, 3), "viscous": (7,), "coulomb": (7,), "armature": (7,),
          "sensor_offset": (7,), "sensor_scale": (7,), "residual_rms": (7,)}
"""Shape of each array of the dynamics fit; a ``NAME_std`` has NAME's shape."""
NONNEGATIVE = ("viscous", "coulomb", "armature", "residual_rms")
SCALE_RANGE = (0.5, 2.0)
"""Plausible torque-sensor scale [1]."""
SERVO_RANGES = {"lag_s": (1e-4, 1.0), "delay_s": (0.0, 0.5), "gain": (0.5, 2.0), "rms_rad_s": (0.0, 10.0),
                "amplitude_rad_s": (0.0, 10.0), "kv": (-1e4, 1e4), "ki": (-1e6, 1e6), "kv_std": (0.0, 1e6),
                "ki_std": (0.0, 1e8), "load_nm": (0.0, 1e4)}
"""Plausible range of each servo field; a joint's gains count only where they are seen
(:func:`gen3jax.calibration.servo.stiffness_seen`: positive, with a small standard error)."""


class CalibrationFileError(Gen3jaxError, ValueError):
    """A calibration file that cannot be used: every bad field, one line each."""


class Calibration(NamedTuple):
    """One arm's calibration (module docstring)."""

    dynamics: Any
    """The :class:`gen3jax.calibration.fit.DynamicsFit`."""
    servo: ServoFit
    report: dict
    """The held-out report: JSON numbers, lists and strings (calibrate's)."""
    arm: dict
    """``robot`` (``"SimArm"`` or the address), ``serial`` and ``firmware`` where known (strings)."""
    date: str
    """When it was measured, ISO 8601 UTC."""
    gen3jax_version: str
    format_version: int = FORMAT_VERSION


def now_utc() -> str:
    """The time now, ISO 8601 UTC, to the second."""
    return datetime.datetime.now(datetime.UTC).replace(microsecond=0).isoformat()


def _listed(value):
    if isinstance(value, tuple) and not hasattr(value, "_fields"):
        return [_listed(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _listed(v) for k, v in value.items()}
    if isinstance(value, str | bool | int | float) or value is None:
        return value
    return np.asarray(value, float).tolist()


def calibration_document(cal: Calibration) -> dict:
    """The JSON object of :func:`write_calibration`."""
    return {"format": CALIBRATION_FORMAT, "format_version": int(cal.format_version),
            "gen3jax_version": str(cal.gen3jax_version), "date": str(cal.date), "arm": dict(cal.arm),
            "dynamics": {k: _listed(v) for k, v in cal.dynamics._asdict().items()},
            "servo": {k: _listed(v) for k, v in cal.servo._asdict().items() if v is not None},
            "report": _listed(cal.report)}


def write_calibration(path, cal: Calibration) -> None:
    """Write ``cal`` to ``path`` atomically (JSON, module docstring), checked first (:func:`check_calibration`):
    CalibrationFileError naming every field :func:`read_calibration` would refuse, and nothing written."""
    check_calibration(cal)
    write_text_atomic(path, json.dumps(calibration_document(cal), indent=1, allow_nan=False) + "\n")


def _array(value, shape, name, problems):
    """``value`` as a float array of ``shape`` (None: any), or None with a line in ``problems``."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        problems.append(f"{name}: must be numbers of shape {shape}, got {str(value)[:40]}")
        return None
    if isinstance(value, bool) or a.dtype == object or (shape is not None and a.shape != shape):
        problems.append(f"{name}: must have shape {shape}, got {a.shape}")
        return None
    if not np.all(np.isfinite(a)):
        problems.append(f"{name}: must be finite numbers")
        return None
    return a


def _read_dynamics(doc, problems):
    from gen3jax.calibration.fit import DynamicsFit

    if not isinstance(doc, dict):
        problems.append("dynamics: must be an object")
        return None
    out = {}
    for field in DynamicsFit._fields:
        name = f"dynamics.{field}"
        if field not in doc:
            problems.append(f"{name}: missing")
            continue
        value = doc[field]
        if field == "unidentified":
            if not (isinstance(value, list) and all(isinstance(v, str) and len(v) <= 1000 for v in value)):
                problems.append(f"{name}: must be a list of strings")
                continue
            out[field] = tuple(value)
            continue
        base = field.removesuffix("_std")
        default = DynamicsFit._field_defaults.get(field)
        if isinstance(default, bool | int | float) and base not in SHAPES:  # a flag or a count or a width
            kind = type(default)
            ok = isinstance(value, bool) if kind is bool else (is_number(value) and (kind is float or (
                isinstance(value, int) and not isinstance(value, bool))))
            if not ok:
                problems.append(f"{name}: must be a {'boolean' if kind is bool else 'number'}, got {value!r}"[:120])
                continue
            out[field] = kind(value)
            continue
        if isinstance(value, dict):  # standard errors as one dict of arrays
            sub = {}
            for key, v in value.items():
                a = _array(v, SHAPES.get(key.removesuffix("_std")), f"{name}.{key}", problems)
                if a is not None and np.any(a < 0):
                    problems.append(f"{name}.{key}: standard errors must be >= 0")
                sub[key] = a
            out[field] = sub
            continue
        a = _array(value, SHAPES.get(base), name, problems)
        if a is None:
            continue
        if field.endswith("_std") and np.any(a < 0):
            problems.append(f"{name}: standard errors must be >= 0")
        elif field == "mass" and not np.all(a > 0):
            problems.append(f"{name}: every link mass must be positive [kg]")
        elif field in NONNEGATIVE and np.any(a < 0):
            problems.append(f"{name}: must be >= 0")
        elif field == "sensor_scale" and not np.all((a >= SCALE_RANGE[0]) & (a <= SCALE_RANGE[1])):
            problems.append(f"{name}: must lie in [{SCALE_RANGE[0]:g}, {SCALE_RANGE[1]:g}]")
        elif field == "L_I":
            for j, I in enumerate(a):  # the model's own rule: symmetric, positive definite, triangle inequality
                try:
                    check_inertia(I, f"{name}[{j}]", "link inertia [kg m^2]")
                except ValueError as err:
                    problems.append(str(err))
        out[field] = a
    extra = set(doc) - set(DynamicsFit._fields)
    if extra:
        problems.append(f"dynamics: unknown field {', '.join(sorted(extra))}")
    return None if len(out) != len(DynamicsFit._fields) else DynamicsFit(**out)


def _read_servo(doc, problems, version):
    if not isinstance(doc, dict):
        problems.append("servo: must be an object")
        return None
    out = {}
    given = [f for f in STIFFNESS_FIELDS if f in doc]
    if version >= 2 and given and len(given) != len(STIFFNESS_FIELDS):
        problems.append(f"servo: {', '.join(STIFFNESS_FIELDS)} go together (the stiffness), got only "
                        f"{', '.join(given)}")
    fields = [f for f in ServoFit._fields if f not in STIFFNESS_FIELDS or (version >= 2 and f in given)]
    for field in fields:
        name = f"servo.{field}"
        if field not in doc:
            problems.append(f"{name}: missing")
            continue
        a = _array(doc[field], (N_JOINTS,), name, problems)
        if a is None:
            continue
        lo, hi = SERVO_RANGES[field]
        if not np.all((a >= lo) & (a <= hi)):
            problems.append(f"{name}: must lie in [{lo:g}, {hi:g}]")
            continue
        out[field] = a
    extra = set(doc) - set(fields)
    if extra:
        problems.append(f"servo: unknown field {', '.join(sorted(extra))}"
                        + (f" (format_version {version} has no servo stiffness)" if version < 2 else ""))
    return None if len(out) != len(fields) or problems else ServoFit(**out)


def _plain(value, depth=0) -> bool:
    """JSON numbers (finite), strings, booleans, null, lists and objects of them (``read_json`` bounds depth)."""
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v, depth + 1) for k, v in value.items())
    if isinstance(value, list):
        return all(_plain(v, depth + 1) for v in value)
    return value is None or isinstance(value, str | bool) or is_number(value)


def read_calibration(path) -> Calibration:
    """Read and check a calibration file (:func:`write_calibration`).

    Raises:
      FileNotFoundError / OSError: unreadable (``files.read_json``'s one line); CalibrationFileError: not a
      calibration file of this format version, or bad fields, one line each ("calibration file PATH: ...").
    """
    return calibration_from_document(read_json(path, "calibration file"), f"calibration file {path}")


def check_calibration(cal: Calibration) -> None:
    """Raise :class:`CalibrationFileError` (one line per bad field) for a calibration :func:`read_calibration` would
    refuse (e.g. a fit outside the physical ranges), so that no file is written that cannot be read."""
    calibration_from_document(json.loads(json.dumps(calibration_document(cal), allow_nan=False)), "calibration")


def calibration_from_document(doc, where: str) -> Calibration:
    """The :class:`Calibration` of a parsed JSON document; CalibrationFileError naming every bad field."""
    if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
        raise CalibrationFileError(f"{where}: not a {CALIBRATION_FORMAT} file")
    version = doc.get("format_version")
    if isinstance(version, bool) or version not in READS_VERSIONS:
        raise CalibrationFileError(f"{where}: format_version {version!r}; this gen3jax reads "
                                   f"{', '.join(str(v) for v in READS_VERSIONS)}")
    problems = []
    for key in ("gen3jax_version", "date"):
        if not (isinstance(doc.get(key), str) and 0 < len(doc[key]) <= 64):
            problems.append(f"{key}: must be a string")
    if isinstance(doc.get("date"), str):
        try:
            datetime.datetime.fromisoformat(doc["date"])
        except ValueError:
            problems.append(f"date: must be an ISO 8601 time, got {doc['date'][:40]!r}")
    arm = doc.get("arm")
    if not (isinstance(arm, dict) and all(isinstance(v, str | None) for v in arm.values())):
        problems.append("arm: must be an object of strings")
        arm = {}
    report = doc.get("report")
    if not (isinstance(report, dict) and _plain(report)):
        problems.append("report: must be an object of finite numbers, strings and lists")
        report = {}
    extra = set(doc) - {"format", "format_version", "gen3jax_version", "date", "arm", "dynamics", "servo", "report"}
    if extra:
        problems.append(f"unknown field {', '.join(sorted(extra))}")
    dynamics = _read_dynamics(doc.get("dynamics"), problems)
    servo = _read_servo(doc.get("servo"), problems, version)
    if problems:
        raise CalibrationFileError("\n".join(f"{where}: {p}" for p in problems))
    return Calibration(dynamics=dynamics, servo=servo, report=report, arm=arm, date=doc["date"],
                       gen3jax_version=doc["gen3jax_version"], format_version=version)


def calibrated_model(model, cal: Calibration):
    """``model`` with the calibration's link inertials (:func:`gen3jax.calibration.fit.model_with_fit`)."""
    from gen3jax.calibration.fit import model_with_fit

    return model_with_fit(model, cal.dynamics)


class TwinOptions(NamedTuple):
    """What the simulated arm and the MJX plant take from a calibration (SI units, shapes (7,))."""

    servo: dict
    """Keyword arguments of :func:`gen3jax.sim.servo.servo_params`: the fitted lag ``tau_lag`` [s] and the gains
    ``Kv`` [N m s/rad], ``Ki`` [N m/rad] (7,), measured where seen, else the plant's given to :func:`twin_options`."""
    latency: int
    """Feedback latency [1 ms periods] (:class:`gen3jax.sim.faults.FaultConfig`)."""
    armature: np.ndarray
    """Reflected rotor inertia [kg m^2] (MuJoCo ``armature``)."""
    damping: np.ndarray
    """Viscous friction [N m s/rad] (MuJoCo ``damping``)."""
    frictionloss: np.ndarray
    """Coulomb friction [N m] (MuJoCo ``frictionloss``)."""
    sensor_offset: np.ndarray
    """Torque-sensor offsets at start [N m] (:class:`gen3jax.sim.sensors.SensorParams` ``offset0``)."""


def twin_options(cal: Calibration, Kv, Ki) -> TwinOptions:
    """The :class:`TwinOptions` of ``cal`` for a plant whose servo gains are ``Kv`` [N m s/rad] and ``Ki``
    [N m/rad] (scalars or (7,)): the joints whose stiffness the calibration measured get its gains."""
    d = cal.dynamics
    return TwinOptions(servo=servo_kwargs(cal.servo, Kv, Ki), latency=feedback_latency(cal.servo),
                       armature=np.asarray(d.armature, float), damping=np.asarray(d.viscous, float),
                       frictionloss=np.asarray(d.coulomb, float), sensor_offset=np.asarray(d.sensor_offset, float))
