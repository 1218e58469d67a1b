"""Hand-guiding feel on the simulated arm: a scenario matrix through the runner, every target with PASS/FAIL.

:func:`collect` runs the matrix (:func:`gen3jax.bench.feel_matrix.scenarios`), each scenario through the
runner on the simulated arm with its row of figures (:func:`gen3jax.bench.feel_run.run_scenario`), and
checks the targets of the feel table over it (:func:`targets`). With the hand-set Cartesian gains the
report also holds the phase margins of the linearised loop (:func:`margins`) and ``bounds``: the lightest
feel whose linearised loop alone keeps each hand stable (:func:`bounds`, from
:mod:`gen3jax.bench.loop_margin`).

A gains file of the mode (``gains_path``, :func:`gains_plan`): a file that records its control rates
(``meta.control_rates_hz``, as ``gen3jax tune`` writes them) is used at those rates only, and the
scenarios at the other rate run the hand-set defaults of that rate
(:func:`gen3jax.control.cartesian.default_cartesian_gains` differs per rate), which the report states
(``gains``); a file whose rates the matrix does not run is refused (:class:`GainsRateError`); a file
that records none is used at every rate (said too).

``mode="admittance"`` (the joint-space law) or ``mode="paper"`` (the report's P-law, at 10 and 20 Hz)
run the same matrix for comparison; ``quick``: 8 scenarios (a few minutes less).
"""

from __future__ import annotations

import math
import time

import numpy as np

from gen3jax.bench.feel_matrix import HAND_DAMPING, HAND_STIFFNESS, PULL_M, PULL_S, STIFF_DAMPING, scenarios
from gen3jax.bench.feel_run import run_scenario
from gen3jax.bench.loop_margin import lightest_stable, phase_margin_deg
from gen3jax.control import cartesian
from gen3jax.control.gains import GainsRateError, gains_rates_hz
from gen3jax.control.laws import get_law

TARGETS = {
    "peak_force_1khz_N": 15.0,
    "peak_force_40hz_N": 30.0,
    "anisotropy": 1.5,
    "growth_max": 1.5,
    "ripple_N": 2.0,
    "release_motion_m": 1e-3,
    "drift_m": 1e-3,
    "limit_violations": 0,
}
"""Targets of the feel table. The peak forces are those of the default gains with the guard: hands of
200-1000 N/m stay inside the linearised loop's stability with 30 degrees of margin (:func:`bounds`), 3000 N/m
does not at either rate (40 Hz: no feel lighter than ~54 N alone), so its peak is the guard's."""


# --- targets -------------------------------------------------------------------------------------


def _values(rows, key, **where):
    out = []
    for r in rows:
        if all((r.get(k) in v) if isinstance(v, tuple | list | set) else r.get(k) == v for k, v in where.items()):
            v = r.get(key)
            if v is not None and (not isinstance(v, float) or math.isfinite(v)):
                out.append(v)
    return out


def targets(rows, rates=(1000.0, 40.0)) -> list[dict]:
    """Every target of the feel table over ``rows`` (``passed`` None where nothing was measured); ``rates``
    [Hz]: the fast and the slow rate of the matrix (the peak-force targets are theirs)."""
    from gen3jax.runtime import metrics

    def check(name, values, target, reduce=max, op="<="):
        if not values:
            return {"name": name, "value": None, "target": target, "passed": None, "op": op}
        v = float(reduce(values))
        return {"name": name, "value": v, "target": target, "passed": bool(v <= target), "op": op}

    xyz = ("x", "y", "z")
    peak = {}
    for rate in rates:
        peak[rate] = [r["peak_force_N"] for r in rows if r["group"] == "matrix" and r["rate_hz"] == rate
                      and r["kind"] == "pull" and r["hand_k"] <= 3000 and r["name"].split("_")[0] in xyz
                      and r.get("peak_force_N") is not None]
    aniso = []
    for rate in rates:
        for k in (k for k in HAND_STIFFNESS if k <= 3000):  # the hands of the peak-force target
            p = [r.get("peak_force_N") for r in rows if r["group"] == "matrix" and r["rate_hz"] == rate
                 and r["hand_k"] == k and r["hand_d"] == HAND_DAMPING and r["name"].split("_")[0] in xyz]
            if len(p) == 3:
                aniso.append(metrics.anisotropy(p))
    pulls = [r for r in rows if r["kind"] != "still"]
    matrix = [r for r in pulls if r["group"] == "matrix"]
    out = [
        check(f"peak force, 20 cm in 1 s, x/y/z, 200-3000 N/m, {rates[0]:g} Hz [N]", peak[rates[0]],
              TARGETS["peak_force_1khz_N"]),
        check(f"peak force, the same at {rates[1]:g} Hz [N]", peak[rates[1]], TARGETS["peak_force_40hz_N"]),
        check("anisotropy, max/min peak force over x, y, z, 200-3000 N/m [1]", [a for a in aniso if math.isfinite(a)],
              TARGETS["anisotropy"]),
        check("oscillation growth over the hold, hand up to 5000 N/m [1]", _values(matrix, "growth"),
              TARGETS["growth_max"]),
        check("force ripple while held still, hand up to 5000 N/m [N]", _values(matrix, "ripple_N"),
              TARGETS["ripple_N"]),
        check("tool motion after let-go, 5 s [m]", _values(pulls, "release_motion_m"),
              TARGETS["release_motion_m"]),
        check("untouched drift, 10 s, identified 1 kg tool / 2 N m offsets, zeroed [m]",
              _values(rows, "drift_m", group="still"), TARGETS["drift_m"]),
        check("limit violations (position, speed, torque), every scenario", _values(rows, "limit_violations"),
              TARGETS["limit_violations"], reduce=sum),
        check("runs stopped early", [int(r["stop_reason"] is not None) for r in rows], 0, reduce=sum),
    ]
    return out


# --- the linearised loop -------------------------------------------------------------------------


def margins(gains_for) -> dict:
    """Phase margins [deg] of the default design at both rates over the hand stiffnesses (damping 10 and 30)."""
    from gen3jax.model import gen3
    from gen3jax.sim import servo

    model = gen3()
    out = {}
    for rate in (1000.0, 40.0):
        g = gains_for(model, round(1000.0 / rate) * 1e-3)
        cutoff, k_o = float(np.asarray(g.cutoff_hz)), float(np.asarray(g.observer_gain)[0])
        m, d = float(np.asarray(g.mass)[0]), float(np.asarray(g.damping)[0])
        out[f"{rate:g}Hz"] = {
            f"{k:g}_d{hd:g}": phase_margin_deg(m, d, rate, k, hd, cutoff, k_o, servo.TAU_LAG)
            for k in HAND_STIFFNESS for hd in (STIFF_DAMPING, HAND_DAMPING)
        }
    return out


PULL_SPEED_M_S = 1.875 * PULL_M / PULL_S
PULL_ACCEL_M_S2 = 5.7735 * PULL_M / PULL_S**2
"""Peak speed [m/s] and acceleration [m/s^2] of the matrix's minimum-jerk pull (15/8 and 10/sqrt(3) of d/T, d/T^2)."""


def bounds(gains_for, margin_deg: float = 30.0) -> dict:
    """The lightest linearly stable feel of each rate and hand (damping 30 N s/m), with the filter and observer of
    the gains: ``{rate: {hand N/m: {"damping", "mass", "peak_N"}}}``, ``peak_N`` = D v + M a + the dead zone's
    inner edge of the matrix's pull (:data:`PULL_SPEED_M_S`, :data:`PULL_ACCEL_M_S2`): the least peak force a
    feel can have whose loop alone (no guard) keeps that hand stable with ``margin_deg`` of phase margin."""
    from gen3jax.model import gen3

    model = gen3()
    out = {}
    for rate in (1000.0, 40.0):
        g = gains_for(model, round(1000.0 / rate) * 1e-3)
        cutoff, k_o = float(np.asarray(g.cutoff_hz)), float(np.asarray(g.observer_gain)[0])
        edge = float(np.asarray(g.deadband)[0] - np.asarray(g.deadband_width)[0])
        rows = {}
        for k in HAND_STIFFNESS:
            d, m = lightest_stable(rate, k, HAND_DAMPING, cutoff, k_o, margin_deg)
            rows[f"{k:g}"] = {"damping": d, "mass": m, "peak_N": d * PULL_SPEED_M_S + m * PULL_ACCEL_M_S2 + edge}
        out[f"{rate:g}Hz"] = rows
    return out


# --- the benchmark -------------------------------------------------------------------------------


def _same_rate(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-6 * max(a, b)


def gains_plan(mode: str, path, rates) -> tuple:
    """``(gains_for, info)``: ``gains_for(model, dt)`` gives the gains of a control period ``dt`` [s]; ``info``
    says which rates run the file (``{"file", "rates_hz" (recorded; None), "file_at_hz", "defaults_at_hz",
    "note"}``; None without a file). Module docstring for the rule.

    Raises:
      GainsRateError: the file records rates and none is one of ``rates`` [Hz].
    """
    from gen3jax.control.gains import load_gains

    defaults = get_law(mode).default_gains
    if path is None:
        return defaults, None
    gains, meta = load_gains(path)
    recorded = gains_rates_hz(meta, path)
    if recorded is None:
        use = tuple(rates)
    else:
        use = tuple(r for r in rates if any(_same_rate(r, f) for f in recorded))
        if not use:
            raise GainsRateError(f"gains file {path} was tuned at {', '.join(f'{r:g}' for r in recorded)} Hz; "
                                 f"bench feel (mode {mode}) runs {', '.join(f'{r:g}' for r in rates)} Hz: none matches")
    rest = tuple(r for r in rates if r not in use)
    if recorded is None:
        note = f"gains {path}: no control rate recorded; used at every rate ({', '.join(f'{r:g}' for r in use)} Hz)"
    else:
        note = (f"gains {path}: tuned at {', '.join(f'{r:g}' for r in recorded)} Hz; used at "
                f"{', '.join(f'{r:g}' for r in use)} Hz" + (f"; the {', '.join(f'{r:g}' for r in rest)} Hz "
                                                           "scenarios run the hand-set defaults" if rest else ""))

    def gains_for(model, dt):
        return gains if any(_same_rate(1.0 / dt, r) for r in use) else defaults(model, dt)

    info = {"file": str(path), "rates_hz": None if recorded is None else list(recorded), "file_at_hz": list(use),
            "defaults_at_hz": list(rest), "note": note}
    return gains_for, info


def collect(mode: str = "cartesian", quick: bool = False, gains_path=None, seed: int = 0, progress=None) -> dict:
    """Run the matrix; ``{"mode", "targets", "rows", "wall_s"}``, with ``"margins"`` and ``"bounds"`` for the
    hand-set Cartesian gains and ``"gains"`` (:func:`gains_plan`'s info) with a gains file (``gains_path``;
    refused before any run: :class:`GainsRateError`). ``progress(row)``, if given, is called after each scenario.
    """
    law = get_law(mode)
    rates = law.rates_hz
    gains_for, gains_info = gains_plan(mode, gains_path, rates)
    controllers: dict = {}
    rows = []
    started = time.perf_counter()
    for sc in scenarios(quick, rates):
        if law.zero_s is None and sc.kind == "still":  # the untouched arm is judged after its zeroing
            continue
        row = run_scenario(sc, mode, gains_for, controllers, seed)
        rows.append(row)
        if progress is not None:
            progress(row)
    report = {"mode": mode, "targets": targets(rows, rates), "rows": rows, "wall_s": time.perf_counter() - started}
    if gains_info is not None:
        report["gains"] = gains_info
    if law is cartesian.LAW and gains_path is None:  # the linearised loop of the Cartesian law
        report["margins"] = margins(gains_for)
        report["bounds"] = bounds(gains_for)
    return report
