"""Hand-guiding feel on the simulated arm: a scenario matrix through the runner, every target with PASS/FAIL.

:func:`collect` runs the matrix (:func:`gen3jax.bench.feel_matrix.scenarios`) and the randomised draws of a
seed (:func:`gen3jax.bench.feel_random.draws`: random reachable starts and Retract, grips, hands on the arm at
start, noise to 3x, drifting offsets, undeclared tools, sensor faults, pulls into limits, reversals, jerks, fast
pulls, at 10/20/40 Hz and 1 kHz), each through the runner on the simulated arm with its row of figures
(:func:`gen3jax.bench.feel_run.run_scenario`, :func:`gen3jax.bench.feel_run.run_random`), and checks the targets
of issue 22's table over all of them (:func:`targets`, :data:`TARGETS`). The undeclared-tool and sensor-fault
rows are met by a stop or a refusal with its reason (the run's ``stop_reason``, or the error the runner raised),
before the tool moves 2 cm, a refusal naming the tool's mass within 20 % (:func:`tool_verdict`,
:func:`fault_verdict`). With the hand-set Cartesian gains the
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
run the same matrix and draws for comparison; ``quick``: 8 matrix scenarios (the draws as many as ``n``; the
default quick run, 8 + :data:`gen3jax.bench.feel_random.N_DEFAULT` draws, 40-odd runs, takes 3-4 minutes on
2 shared cores).
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np

from gen3jax.bench.feel_matrix import HAND_DAMPING, HAND_STIFFNESS, PULL_M, PULL_S, STIFF_DAMPING, scenarios
from gen3jax.bench.feel_random import N_DEFAULT, RATES, draws
from gen3jax.bench.feel_run import run_random, run_scenario
from gen3jax.bench.loop_margin import lightest_stable, phase_margin_deg
from gen3jax.control import cartesian, stability
from gen3jax.control.gains import GainsRateError, gains_rates_hz
from gen3jax.control.laws import get_law
from gen3jax.types import Gen3jaxError


class FeelSelectionError(Gen3jaxError):
    """``--only`` names no scenario of the run."""

TARGETS = {
    "peak_force_1khz_N": 15.0,
    "anisotropy": 1.5,
    "bound_ratio": 1.0,
    "growth_max": 1.5,
    "ripple_N": 2.0,
    "release_motion_m": 1e-3,
    "release_motion_near_m": 2e-3,
    "limit_release_m": 2e-3,
    "drift_m": 1e-3,
    "guide_s": 1.0,
    "tool_motion_m": 0.02,
    "mass_rel": 0.2,
    "fault_motion_m": 0.02,
}
"""The targets of issue 22's table. A pull at 40, 20 or 10 Hz meets "the printed bound" when its peak force is
at most the peak of the lightest feel whose linearised loop alone keeps its hand (stiffness and damping) stable
with 30 degrees of margin, with the filter and observer of the Cartesian defaults of that rate
(:func:`bound_peak_N`; ``bound_ratio`` = peak / bound <= 1), and "stable": growth <= 1.5 and no stop."""
MARGIN_DEG = 3.0
"""The start's distance from the limits [deg] at or beyond which the tighter targets hold (Retract included)."""


# --- targets -------------------------------------------------------------------------------------


def _values(rows, key, **where):
    out = []
    for r in rows:
        if all((r.get(k) in v) if isinstance(v, tuple | list | set) else r.get(k) == v for k, v in where.items()):
            v = r.get(key)
            if v is not None and (not isinstance(v, float) or math.isfinite(v)):
                out.append(v)
    return out


@functools.cache
def bound_peak_N(rate_hz: float, hand_k: float, hand_d: float) -> float:
    """The printed bound [N] of a pull at ``rate_hz`` with a hand of ``hand_k`` [N/m] and ``hand_d`` [N s/m]:
    D v + M a + the dead zone's inner edge of the 20 cm / 1 s pull for the lightest feel (D, M) whose loop
    alone keeps that hand stable with 30 degrees of margin (the Cartesian defaults' filter and observer)."""
    from gen3jax.model import gen3

    g = cartesian.default_cartesian_gains(gen3(), round(1000.0 / rate_hz) * 1e-3)
    cutoff, k_o = float(np.asarray(g.cutoff_hz)), float(np.asarray(g.observer_gain)[0])
    edge = float(np.asarray(g.deadband)[0] - np.asarray(g.deadband_width)[0])
    d, m = lightest_stable(rate_hz, hand_k, hand_d, cutoff, k_o)
    return d * PULL_SPEED_M_S + m * PULL_ACCEL_M_S2 + edge


def _is_xyz(r) -> bool:
    return r["group"] == "matrix" and r["kind"] == "pull" and r["name"].split("_")[0] in ("x", "y", "z")


def _start_ok(r) -> bool:
    """A start at least :data:`MARGIN_DEG` from the limits, or Retract."""
    return r.get("margin_deg", 90.0) >= MARGIN_DEG or (r.get("params") or {}).get("start") == "retract"


def _feel_pulls(rows, rate):
    """The 20 cm / 1 s pulls of a 200-3000 N/m hand at ``rate`` from a start of :func:`_start_ok`."""
    return [r for r in rows if r["rate_hz"] == rate and r.get("peak_force_N") is not None and _start_ok(r)
            and ((_is_xyz(r) and r["hand_k"] <= 3000) or r["kind"] in ("pull3", "pull_rates"))]


def _anisotropies(rows, rate) -> list[float]:
    """max/min peak force over each triple of orthogonal pulls at ``rate``: the matrix's x, y, z of each hand
    (damping :data:`HAND_DAMPING`) and each ``pull3`` draw."""
    from gen3jax.runtime import metrics

    sets: dict = {}
    for r in _feel_pulls(rows, rate):
        if r["kind"] == "pull3":
            key = r["set"]
        elif r["group"] == "matrix" and r["hand_d"] == HAND_DAMPING:
            key = ("matrix", r["hand_k"])
        else:
            continue
        sets.setdefault(key, []).append(r["peak_force_N"])
    return [a for p in sets.values() if len(p) == 3 for a in [metrics.anisotropy(p)] if math.isfinite(a)]


def _stopped(r) -> bool:
    return r.get("stop_reason") is not None


def _quick(r) -> bool:
    """Reversals, jerks, 0.5 m/s pulls and hands to 5000 N/m."""
    return (r["kind"] in ("reversal", "jerk", "fast") or r["name"].startswith(("fast_", "jerk_"))
            or (r["group"] == "matrix" and r.get("hand_k") == 5000.0))


def _limit(r) -> bool:
    return r["kind"] == "limit_pull" or r["name"].startswith(("near_j4_limit", "near_j6_limit"))


def tool_verdict(r) -> bool:
    """An undeclared tool's row passes: refused or stopped (``stop_reason``) with the tool moved less than
    2 cm before it, and a mass named (``named_kg``, read from the reason and the lines) within 20 %."""
    named, true = r.get("named_kg"), r.get("tool_kg")
    return bool(_stopped(r) and r.get("motion_before_stop_m", 1.0) < TARGETS["tool_motion_m"] and named is not None
                and true and abs(named - true) <= TARGETS["mass_rel"] * true)


def fault_verdict(r) -> bool:
    """A sensor fault's row passes: stopped with a reason and the tool never 2 cm from its start."""
    return bool(_stopped(r) and r.get("motion_m", 1.0) < TARGETS["fault_motion_m"])


def targets(rows, rates=(1000.0, 40.0)) -> list[dict]:
    """The targets of issue 22's table over ``rows`` (the matrix's and the randomised draws'); ``passed`` None
    where nothing was measured. ``rates`` [Hz]: the matrix's (the slower rates of the table are those below
    1 kHz of ``rates`` and of the rows)."""
    from gen3jax.bench.feel_random import FAULT_KINDS

    def check(name, values, target, reduce=max, op="<="):
        if not values:
            return {"name": name, "value": None, "target": target, "passed": None, "op": op}
        v = float(reduce(values))
        return {"name": name, "value": v, "target": target, "passed": bool(v <= target), "op": op}

    def count(name, judged, ok):
        """Rows failing ``ok`` among ``judged`` (target 0); None when none was judged."""
        judged = list(judged)
        out = check(name, [sum(0 if ok(r) else 1 for r in judged)] if judged else [], 0, reduce=sum)
        out["of"] = len(judged)
        return out

    fast = 1000.0
    out = [
        check(f"peak force, 20 cm in 1 s, 200-3000 N/m, any start >= 3 deg (Retract incl.), {fast:g} Hz [N]",
              [r["peak_force_N"] for r in _feel_pulls(rows, fast)], TARGETS["peak_force_1khz_N"]),
        check(f"anisotropy, max/min peak over 3 orthogonal pulls, {fast:g} Hz [1]", _anisotropies(rows, fast),
              TARGETS["anisotropy"]),
    ]
    slow_rates = sorted({r["rate_hz"] for r in rows if r["rate_hz"] != fast} | set(rates) - {fast}, reverse=True)
    slow = []
    for rate in slow_rates:
        pulls = [r for r in _feel_pulls(rows, rate) if r.get("hand_d")]
        slow += pulls
        out.append(check(f"the same at {rate:g} Hz: peak / the printed bound [1]",
                         [r["peak_force_N"] / bound_peak_N(rate, r["hand_k"], r["hand_d"]) for r in pulls],
                         TARGETS["bound_ratio"]))
    out.append(count("  and stable at the slower rates: growth > 1.5 or a stop [rows]", slow,
                     lambda r: not _stopped(r) and (r.get("growth") or 0.0) <= TARGETS["growth_max"]))
    lim = [r for r in rows if _limit(r)]
    out += [
        check("pull into a limit: limit violations [samples]", [r["limit_violations"] for r in lim], 0, reduce=sum),
        count("pull into a limit: stops [rows]", lim, lambda r: not _stopped(r)),
        check("pull into a limit: tool motion after let-go [m]", _values(lim, "release_motion_m"),
              TARGETS["limit_release_m"]),
    ]
    quick = [r for r in rows if _quick(r)]
    out += [
        check("reversals, jerks, 0.5 m/s, hands to 5000 N/m: growth [1]", _values(quick, "growth"),
              TARGETS["growth_max"]),
        count("reversals, jerks, 0.5 m/s, hands to 5000 N/m: stops [rows]", quick, lambda r: not _stopped(r)),
        check("reversals, jerks, 0.5 m/s, hands to 5000 N/m: ripple once held [N]", _values(quick, "ripple_N"),
              TARGETS["ripple_N"]),
    ]
    released = [r for r in rows if r.get("kind") != "tool" and r.get("release_motion_m") is not None]
    out += [
        check("tool motion after let-go, 5 s, start >= 3 deg from limits [m]",
              [r["release_motion_m"] for r in released if r.get("margin_deg", 90.0) >= MARGIN_DEG],
              TARGETS["release_motion_m"]),
        check("tool motion after let-go, 5 s, start nearer [m]",
              [r["release_motion_m"] for r in released if r.get("margin_deg", 90.0) < MARGIN_DEG],
              TARGETS["release_motion_near_m"]),
    ]
    starts = [r for r in rows if r["kind"] in ("grip_start", "noisy_start")]
    out += [
        count("start-up, noise to 3x or a hand on it: not guiding 1 s after the let-go [rows]", starts,
              lambda r: bool(r.get("guided"))),
        count("start-up with a hand on it: no line saying why it waits [rows]",
              [r for r in starts if r["kind"] == "grip_start"], lambda r: bool(r.get("clear_line"))),
        count("undeclared tool >= 0.3 kg: not refused before 2 cm, mass named within 20 % [rows]",
              [r for r in rows if r["kind"] == "tool"], tool_verdict),
    ]
    for kind in FAULT_KINDS:
        out.append(count(f"sensor fault {kind[6:]}, untouched: not stopped with its reason before 2 cm [rows]",
                         [r for r in rows if r["kind"] == kind], fault_verdict))
    out.append(check("untouched drift, 60 s drifting offsets <= 0.05 N m/s at every rate (and the matrix's) [m]",
                     _values([r for r in rows if r["kind"] in ("still", "drift")], "drift_m"), TARGETS["drift_m"]))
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


BOUND_RATES = (1000.0, 100.0, 40.0, 20.0, 10.0)
"""The rates whose bounds the report prints [Hz]."""


def bounds(gains_for, margin_deg: float = stability.BOUND_MARGIN_DEG, rates=BOUND_RATES) -> dict:
    """The lightest linearly stable feel of each rate and hand (damping 30 N s/m), with the filter and observer of
    the gains: ``{rate: {hand N/m: {"damping", "mass", "peak_N"}}}``, ``peak_N`` = D v + M a + the dead zone's
    inner edge of the matrix's pull (:data:`PULL_SPEED_M_S`, :data:`PULL_ACCEL_M_S2`) of the feel with the least
    damping whose loop alone (no guard) keeps that hand stable with ``margin_deg`` of phase margin (and the least
    mass that allows it: :func:`gen3jax.bench.loop_margin.lightest_stable`). Not always the least peak: with a hand
    damped more than the virtual damping the least damping needs kilograms of mass, and a lighter, more damped feel
    can peak lower (a 266 N/m, 37 N s/m hand at 40 Hz: 10.1 N s/m with 5 kg against 20.5 N s/m with 0.05 kg)."""
    from gen3jax.model import gen3

    model = gen3()
    out = {}
    for rate in rates:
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


def collect(mode: str = "cartesian", quick: bool = False, gains_path=None, seed: int = 0, progress=None,
            n: int = N_DEFAULT, only: str | None = None, calibration=None) -> dict:
    """Run the matrix and ``n`` randomised draws of ``seed`` (:mod:`gen3jax.bench.feel_random`); ``{"mode",
    "targets", "rows", "wall_s", "seed", "n"}``, with ``"margins"`` and ``"bounds"`` for the hand-set Cartesian
    gains and ``"gains"`` (:func:`gains_plan`'s info) with a gains file (``gains_path``; refused before any run:
    :class:`GainsRateError`). ``only``: the one matrix scenario or draw of that name (``r007``, a row's name).
    ``progress(row)``, if given, is called after each run. ``calibration`` (a
    :class:`gen3jax.calibration.file.Calibration`): every arm and controller model is that calibration's twin.
    """
    law = get_law(mode)
    rates = law.rates_hz
    matrix = [sc for sc in scenarios(quick, rates) if only is None or sc.name == only]
    randomised = draws(seed, n, only)
    if only is not None and not matrix and not randomised:
        raise FeelSelectionError(f"--only {only}: no matrix scenario or draw of seed {seed} has that name")
    gains_for, gains_info = gains_plan(mode, gains_path, tuple(rates) + tuple(r for r in RATES if r not in rates))
    controllers: dict = {}
    rows = []
    started = time.perf_counter()
    for sc in matrix:
        if law.zero_s is None and sc.kind == "still":  # the untouched arm is judged after its zeroing
            continue
        row = run_scenario(sc, mode, gains_for, controllers, seed, calibration)
        rows.append(row)
        if progress is not None:
            progress(row)
    for d in randomised:
        row = run_random(d, mode, gains_for, controllers, seed, calibration)
        rows.append(row)
        if progress is not None:
            progress(row)
    report = {"mode": mode, "seed": seed, "n": n, "targets": targets(rows, rates), "rows": rows,
              "wall_s": time.perf_counter() - started}
    if gains_info is not None:
        report["gains"] = gains_info
    if law is cartesian.LAW and gains_path is None:  # the linearised loop of the Cartesian law
        report["margins"] = margins(gains_for)
        report["bounds"] = bounds(gains_for)
    return report
