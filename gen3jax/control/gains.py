"""Gains of the drag controllers as pytrees, their hand-set defaults, validation and gains files.

Every field is an array in SI units, so a gains value can be traced by ``jit``, batched by
``vmap`` (one row per scenario) and differentiated by ``jax.grad`` (tuning). Per-joint fields have
shape (7,); the limit-repulsion fields have shape (3,), one entry per joint with position limits
(joints 2, 4 and 6, 0-based indices :data:`LIMITED_JOINTS`).

A gains file is JSON::

    {"format": "gen3jax.gains", "version": 1, "kind": "admittance",
     "gains": {"damping": [...], ...}, "meta": {...}}

written by :func:`save_gains` (a tuning run) and read by :func:`load_gains` (``gen3jax drag
--gains FILE``); both validate.
"""

from __future__ import annotations

import json
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax.files import read_text, write_text_atomic
from gen3jax.model.types import N_JOINTS, Model
from gen3jax.types import Gen3jaxError

LIMITED_JOINTS = (1, 3, 5)
"""0-based indices of the Gen3 joints with position limits (joints 2, 4, 6); the others are continuous."""

GAINS_FORMAT = "gen3jax.gains"
GAINS_VERSION = 1


class AdmittanceGains(NamedTuple):
    """Gains of :func:`gen3jax.control.admittance.controller_step` in mode ``"admittance"``."""

    inertia_scale: Any
    """Virtual inertia as a scale of the arm's own, shape (7,) [1]: M_v = S M(q) S, S = diag(sqrt(scale))
    (inertia ``"scaled_m"``)."""
    inertia: Any
    """Diagonal virtual inertia [kg m^2], shape (7,) (inertia ``"diagonal"``)."""
    damping: Any
    """Virtual damping D_v [N m s/rad], shape (7,)."""
    stiffness: Any
    """Virtual stiffness K_v toward the anchor pose [N m/rad], shape (7,) (0: off)."""
    deadband: Any
    """Half-width of the torque deadband [N m], shape (7,)."""
    deadband_width: Any
    """Half-width of the smooth transition around the deadband edge [N m], shape (7,)."""
    cutoff_hz: Any
    """Cut-off frequency of the first-order low-pass on the external torque [Hz], shape (7,)."""
    speed_fraction: Any
    """Speed limit as a fraction of the model's ``qd_max``, shape (7,), in (0, 1]."""
    accel_max: Any
    """Acceleration limit of the commanded motion [rad/s^2], shape (7,)."""
    repulsion_gain: Any
    """Stiffness of the limit-repulsion potential [N m/rad], shape (3,) (joints 2, 4, 6; 0: off)."""
    repulsion_zone: Any
    """Width of the zone inside each position limit where repulsion acts [rad], shape (3,)."""
    observer_gain: Any
    """Momentum-observer gain K_O [1/s], shape (7,) (observer ``"momentum"``)."""


class PaperGains(NamedTuple):
    """Gains of the report's Algorithm 1 (mode ``"paper"``)."""

    k: Any
    """Position gain of the speed command qd_u = -k (q - q_d) [1/s], shape ()."""
    threshold: Any
    """Torque threshold: measured torques with |tau| below it are zeroed [N m], shape (7,)."""


_SHAPES = {
    "admittance": {name: ((3,) if name.startswith("repulsion") else (N_JOINTS,)) for name in AdmittanceGains._fields},
    "paper": {"k": (), "threshold": (N_JOINTS,)},
}
# Sign requirements per field: "pos" (> 0), "nonneg" (>= 0), "fraction" (in (0, 1]).
_SIGNS = {
    "inertia_scale": "pos",
    "inertia": "pos",
    "damping": "pos",
    "stiffness": "nonneg",
    "deadband": "nonneg",
    "deadband_width": "pos",
    "cutoff_hz": "pos",
    "speed_fraction": "fraction",
    "accel_max": "pos",
    "repulsion_gain": "nonneg",
    "repulsion_zone": "pos",
    "observer_gain": "pos",
    "k": "pos",
    "threshold": "nonneg",
}
FASTEST_RATE_HZ = 1000.0
"""The fastest control loop gains are used at (the simulated arm, Kortex low level) [Hz]."""


class Bound(NamedTuple):
    """The physically plausible range of a gains field, [lo, hi] (hi excluded where ``hi_open``)."""

    lo: float
    hi: float
    unit: str
    why: str
    hi_open: bool = False


BOUNDS = {
    "inertia_scale": Bound(1e-2, 100.0, "", "a scale of the arm's own inertia"),
    "inertia": Bound(1e-3, 50.0, "kg m^2", "lighter feels weightless and rings, heavier cannot be moved"),
    "damping": Bound(0.1, 1000.0, "N m s/rad", "a floor: below it a push gives runaway speeds"),
    "stiffness": Bound(0.0, 500.0, "N m/rad", "a spring the hand can still move"),
    "deadband": Bound(0.0, 50.0, "N m", "above the joints' torques nothing would move"),
    "deadband_width": Bound(0.0, 50.0, "N m", "above the joints' torques"),
    "cutoff_hz": Bound(0.1, FASTEST_RATE_HZ / 2, "Hz", "below the Nyquist frequency of the 1 kHz loop", True),
    "speed_fraction": Bound(0.0, 1.0, "", "a fraction of the speed limit"),
    "accel_max": Bound(1e-2, 100.0, "rad/s^2", "a plausible joint acceleration limit"),
    "repulsion_gain": Bound(0.0, 1000.0, "N m/rad", "a spring the hand can still move"),
    "repulsion_zone": Bound(0.0, 1.0, "rad", "a zone inside the position limits"),
    "observer_gain": Bound(1.0, FASTEST_RATE_HZ, "1/s", "below the 1 kHz control rate", True),
    "k": Bound(0.1, FASTEST_RATE_HZ, "1/s", "k dT < 1 at the 1 kHz control rate", True),
    "threshold": Bound(0.0, 50.0, "N m", "above the joints' torques nothing would move"),
}
"""Plausible range per field, checked after the sign (:func:`validate_gains`). The hand-set defaults and
tuning's range (a factor of 10 either way of them, :mod:`gen3jax.tuning.params`) lie well inside."""
_KINDS = {"admittance": AdmittanceGains, "paper": PaperGains}


def _cartesian():
    """:mod:`gen3jax.control.cartesian` (imported when needed: it imports this module)."""
    from gen3jax.control import cartesian

    return cartesian


def _classes() -> dict:
    """Kind of a gains file -> its NamedTuple (``"cartesian"``: :class:`gen3jax.control.cartesian.CartesianGains`)."""
    return {**_KINDS, "cartesian": _cartesian().CartesianGains}


def _kind(gains) -> str:
    for kind, cls in _classes().items():
        if isinstance(gains, cls):
            return kind
    raise TypeError(f"gains: expected AdmittanceGains, PaperGains or CartesianGains, got {type(gains).__name__}")


def _arrays(values: dict, cls, dtype):
    return cls(**{k: jnp.asarray(np.asarray(v, dtype=float), dtype=dtype) for k, v in values.items()})


def default_gains(model: Model) -> AdmittanceGains:
    """Hand-set admittance gains that feel light and stay stable at 1 kHz (dtype of the model).

    Chosen so that a push of about 5 N m on a shoulder/elbow joint (10 N at half a metre) or 1 N m
    on a wrist joint gives 0.4-0.5 rad/s ((|tau| - deadband) / damping), with virtual time constants
    m/D of 30-50 ms, a deadband above the torque noise and model error of the sensors, and a 5 Hz
    torque filter.
    """

    def per_joint(big, wrist):  # joints 1-4 (shoulder, elbow), joints 5-7 (wrist)
        return [big] * 4 + [wrist] * 3

    values = dict(
        inertia_scale=[1.0] * N_JOINTS,
        inertia=[0.5, 0.5, 0.3, 0.3, 0.05, 0.05, 0.05],
        damping=per_joint(10.0, 1.5),
        stiffness=[0.0] * N_JOINTS,
        deadband=per_joint(1.0, 0.3),
        deadband_width=per_joint(0.5, 0.15),
        cutoff_hz=[5.0] * N_JOINTS,
        speed_fraction=[0.5] * N_JOINTS,
        accel_max=per_joint(3.0, 6.0),
        repulsion_gain=[20.0, 20.0, 3.0],
        repulsion_zone=[0.2, 0.2, 0.2],
        observer_gain=[50.0] * N_JOINTS,
    )
    return _arrays(values, AdmittanceGains, model.dtype)


def default_paper_gains(model: Model) -> PaperGains:
    """Gains for Algorithm 1 that stay stable at 1 kHz (k dT = 0.01); not the report's own numbers."""
    return _arrays({"k": 10.0, "threshold": [1.0] * N_JOINTS}, PaperGains, model.dtype)


def _first_bad(bad, v):
    """(``[i]`` or ``""``, value) of the first True entry of ``bad``."""
    idx = tuple(np.argwhere(np.atleast_1d(bad))[0])
    return (f"[{idx[0]}]" if v.ndim else ""), np.atleast_1d(v)[idx]


def validate_gains(gains) -> None:
    """Raise ValueError naming the field (and joint) with a wrong shape, NaN/inf, a bad sign or an implausible value.

    The plausible ranges are :data:`BOUNDS` (e.g. the observer gain below the 1 kHz control rate, the
    torque cut-off below its Nyquist frequency, floors on damping and inertia). Skipped for traced
    values (inside jit/grad), where the checks cannot run.
    """
    kind = _kind(gains)
    if kind == "cartesian":
        _cartesian().validate_cartesian_gains(gains)
        return
    for field, shape in _SHAPES[kind].items():
        value = getattr(gains, field)
        if isinstance(value, jax.core.Tracer):
            return
        v = np.asarray(value, dtype=float)
        if v.shape != shape:
            raise ValueError(f"gains: {field} must have shape {shape}, got {v.shape}")
        sign = _SIGNS[field]
        bad = ~np.isfinite(v)
        what = "is not finite"
        if not bad.any():
            if sign == "pos":
                bad, what = v <= 0.0, "must be > 0"
            elif sign == "nonneg":
                bad, what = v < 0.0, "must be >= 0"
            else:
                bad, what = (v <= 0.0) | (v > 1.0), "must be in (0, 1]"
        if bad.any():
            where, got = _first_bad(bad, v)
            raise ValueError(f"gains: {field}{where} {what}, got {got}")
        b = BOUNDS[field]
        bad = (v < b.lo) | ((v >= b.hi) if b.hi_open else (v > b.hi))
        if bad.any():
            where, got = _first_bad(bad, v)
            allowed = f"[{b.lo:g}, {b.hi:g}{')' if b.hi_open else ']'}" + (f" {b.unit}" if b.unit else "")
            raise ValueError(f"gains: {field}{where} = {got:g} is implausible: allowed {allowed} ({b.why})")


def save_gains(path, gains, meta: dict | None = None) -> None:
    """Write gains (validated first) and free-form JSON metadata to ``path``.

    Raises:
      ValueError: invalid gains, or ``meta`` that JSON cannot hold.
    """
    validate_gains(gains)
    doc = {
        "format": GAINS_FORMAT,
        "version": GAINS_VERSION,
        "kind": _kind(gains),
        "gains": {k: np.asarray(v, dtype=float).tolist() for k, v in gains._asdict().items()},
        "meta": dict(meta or {}),
    }
    try:
        text = json.dumps(doc, indent=1, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ValueError(f"gains file {path}: meta is not JSON-serialisable ({err})") from err
    write_text_atomic(path, text + "\n")


def load_gains(path, dtype=None) -> tuple:
    """Read a gains file written by :func:`save_gains`.

    Args:
      path: the JSON file.
      dtype: array dtype; default the JAX default float (float64 with ``jax_enable_x64``).

    Returns:
      (gains, meta): validated :class:`AdmittanceGains`, :class:`PaperGains` or
      :class:`gen3jax.control.cartesian.CartesianGains`, and the metadata dict.

    Raises:
      FileNotFoundError: no such file; OSError: a folder or an unreadable file.
      ValueError: not JSON (truncated), not a gains file, an unknown version or kind, missing or
        unknown fields, values that are not numbers (``true`` included), or invalid or implausible
        values (:func:`validate_gains`); the message names the file and the field.
    """
    text = read_text(path, "gains file")
    try:
        doc = json.loads(text, parse_constant=lambda c: math.nan)  # NaN/Infinity read, then rejected
    except json.JSONDecodeError as err:
        raise ValueError(f"gains file {path}: not JSON, truncated or malformed ({err})") from err
    if not isinstance(doc, dict) or doc.get("format") != GAINS_FORMAT:
        raise ValueError(f"gains file {path}: not a gains file (format must be {GAINS_FORMAT!r})")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= GAINS_VERSION:
        raise ValueError(f"gains file {path}: unsupported version {version!r} (this gen3jax reads 1-{GAINS_VERSION})")
    kind = doc.get("kind")
    classes = _classes()
    if not isinstance(kind, str) or kind not in classes:
        raise ValueError(f"gains file {path}: unknown kind {kind!r}; expected one of {sorted(classes)}")
    values, meta = doc.get("gains"), doc.get("meta", {})
    if not isinstance(values, dict) or not isinstance(meta, dict):
        raise ValueError(f"gains file {path}: 'gains' and 'meta' must be objects")
    fields = set(classes[kind]._fields)
    if missing := sorted(fields - set(values)):
        raise ValueError(f"gains file {path}: missing field(s) {missing}")
    if unknown := sorted(set(values) - fields):
        raise ValueError(f"gains file {path}: unknown field(s) {unknown}")
    for field in classes[kind]._fields:
        value = values[field]
        items = value if isinstance(value, list) else [value]
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in items):
            raise ValueError(f"gains file {path}: {field} must be a number or a list of numbers "
                             f"(not true/false, null or text), got {json.dumps(value)[:60]}")
    gains = _arrays(values, classes[kind], dtype)
    try:
        validate_gains(gains)
    except ValueError as err:
        raise ValueError(f"gains file {path}: {err}") from err
    return gains, meta


class GainsRateError(Gen3jaxError, ValueError):
    """A gains file tuned at control rates none of which the run uses."""


def gains_rates_hz(meta: dict, path) -> tuple | None:
    """The control rates [Hz] a gains file records (``meta["control_rates_hz"]``), or None if it records none.

    Raises:
      ValueError: a record that is not a non-empty list of positive, finite numbers (names the file).
    """
    rates = meta.get("control_rates_hz") if isinstance(meta, dict) else None
    if rates is None:
        return None
    ok = isinstance(rates, list) and rates and all(
        isinstance(r, int | float) and not isinstance(r, bool) and math.isfinite(r) and r > 0 for r in rates)
    if not ok:
        raise ValueError(f"gains file {path}: meta.control_rates_hz must be a list of rates > 0 [Hz], got {rates!r}")
    return tuple(float(r) for r in rates)


def check_gains_rate(meta: dict, path, rate_hz: float) -> None:
    """Refuse a gains file whose recorded control rates (:func:`gains_rates_hz`) do not include ``rate_hz``
    [Hz] (relative tolerance 1e-6); a file that records none passes.

    Raises:
      GainsRateError: the file records rates and ``rate_hz`` is not one of them (names the file and the rates).
    """
    recorded = gains_rates_hz(meta, path)
    if recorded is not None and not any(abs(rate_hz - r) <= 1e-6 * max(rate_hz, r) for r in recorded):
        raise GainsRateError(f"gains file {path} was tuned at {', '.join(f'{r:g}' for r in recorded)} Hz, "
                             f"not at the control rate {rate_hz:g} Hz (tune at this rate, or use the defaults)")
