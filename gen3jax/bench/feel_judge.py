"""The judge of a tuned gains file: ``bench feel`` with it against ``bench feel`` with the defaults, on one twin.

Issue 24's figure of merit (item 3): a gains file is recommended over the hand-set defaults only if, on the same
bench (:func:`gen3jax.bench.feel.collect`: the same matrix, draws, seed and twin), with ``r`` = tuned / defaults
of each target's value (every target of :func:`gen3jax.bench.feel.targets` is "at most", so lower is better):

- **no target lost**: none that the defaults pass fails with the file;
- **none worse by more than 5 %**: ``r <= 1 +`` :data:`WORSE_TOL` for every figure measured in both runs;
- **lighter or stiller**: ``r < 1`` for a peak-force figure (:data:`PEAK_FIGURES`) or a let-go figure
  (:data:`LET_GO_FIGURES`).

The figures are the targets' values and, because a file runs only at the rates it was tuned at (a target's value
is the worst row of every rate), the worst row of each figure at those rates (:func:`rate_figures`: peak force,
let-go motion, ripple, growth, stops, limit violations), judged by the same rules.

``r`` of a figure 0 in both runs is 1, of one that is 0 only with the defaults inf (a count of rows from 0 up).
A figure only one run measured is listed, not judged (the benches differ in nothing but the gains, so this happens
only where a run stops before the figure). :func:`judge` runs both benches and returns :func:`compare`'s verdict;
:func:`recommend` writes the file a tuning recommends (the tuned gains if the verdict holds, else the defaults);
:func:`format_judgement` prints the ratio table. ``gen3jax tune --calibration FILE`` ends with them
(:func:`judge_run`), and
``gen3jax bench feel --gains FILE --against-defaults`` runs :func:`judge` alone.
"""

from __future__ import annotations

import json
import math
import pathlib

from gen3jax.bench.feel import collect
from gen3jax.bench.feel_random import N_DEFAULT
from gen3jax.control.gains import load_gains, save_gains
from gen3jax.control.laws import get_law
from gen3jax.files import json_safe, write_text_atomic
from gen3jax.tuning.results import write_results

__all__ = ["LET_GO_FIGURES", "PEAK_FIGURES", "RATE_FIGURES", "WORSE_TOL", "compare", "format_judgement", "judge",
           "judge_run", "rate_figures", "recommend"]

WORSE_TOL = 0.05
"""How much worse than the defaults any figure may be, as a fraction of the defaults' value (issue 24: 5 %)."""
PEAK_FIGURES = ("peak force,", "the same at ", "at the file's rates: peak force")
"""Name prefixes of bench feel's peak-force targets: the 1 kHz peak and, at the slower rates, peak / bound."""
LET_GO_FIGURES = ("tool motion after let-go", "pull into a limit: tool motion after let-go",
                  "at the file's rates: tool motion after let-go")
"""Name prefixes of bench feel's let-go targets: the motion after the let-go, far from and near the limits, and
after a pull into a limit."""


RATE_FIGURES = (("peak_force_N", "peak force while gripped, worst row [N]", max),
                ("release_motion_m", "tool motion after let-go, worst row [m]", max),
                ("ripple_N", "ripple once held, worst row [N]", max),
                ("growth", "growth over the hold, worst row [1]", max),
                ("stop_reason", "stops of rows a hand guides [rows]", None),
                ("limit_violations", "limit violations [samples]", sum))
"""The row figures :func:`rate_figures` takes at the file's rates: ``(row key, name, reduction)``."""


def rate_figures(rows: list, rates) -> list:
    """The worst row of each figure of :data:`RATE_FIGURES` over the ``rows`` of bench feel (its report's) run at
    ``rates`` [Hz], as target-like dicts (``name``, ``value``, ``target`` None, ``passed`` None; ``value`` None
    where no row has it). Stops count the rows a hand grips (``peak_force_N`` measured) that stopped: the fault
    and tool rows stop on purpose."""
    at = [r for r in rows if any(abs(r["rate_hz"] - f) <= 1e-6 * f for f in rates)]
    out = []
    for key, name, reduce in RATE_FIGURES:
        if key == "stop_reason":
            guided = [r for r in at if r.get("peak_force_N") is not None]
            values = [sum(1 for r in guided if r.get("stop_reason"))] if guided else []
        else:
            values = [float(r[key]) for r in at if r.get(key) is not None and math.isfinite(float(r[key]))]
        out.append({"name": f"at the file's rates: {name}", "value": float(reduce(values)) if reduce and values
                    else (float(values[0]) if values else None), "target": None, "passed": None, "op": "<="})
    return out


def _ratio(before: float, after: float) -> float:
    """tuned / defaults of a figure (1 when both are 0, inf when only the defaults' is 0)."""
    if before == 0.0:
        return 1.0 if after == 0.0 else math.inf
    return after / before


def _kind(name: str) -> str | None:
    if name.startswith(LET_GO_FIGURES):
        return "let_go"
    if name.startswith(PEAK_FIGURES):
        return "peak"
    return None


def compare(defaults_targets: list, tuned_targets: list, worse_tol: float = WORSE_TOL) -> dict:
    """The figure of merit (module docstring) of two target lists of :func:`gen3jax.bench.feel.targets`.

    Returns ``{"holds", "failed" [str], "better" [str], "rows"}``: ``rows`` one per target of both lists
    (``name``, ``defaults``, ``tuned``, ``ratio`` (None where a run did not measure it), ``passed_defaults``,
    ``passed_tuned``, ``kind`` ("peak", "let_go" or None), ``verdict``: "lost", "worse", "better", "same",
    "n/a"); ``failed`` says each reason the verdict fails in words.

    Raises:
      ValueError: the lists name different targets (not the same bench).
    """
    names_d, names_t = [t["name"] for t in defaults_targets], [t["name"] for t in tuned_targets]
    if names_d != names_t:
        raise ValueError(f"feel judge: the two benches check different targets ({sorted(set(names_d) ^ set(names_t))})")
    rows, failed, better = [], [], []
    for d, t in zip(defaults_targets, tuned_targets, strict=True):
        name, kind = d["name"], _kind(d["name"])
        row = {"name": name, "defaults": d["value"], "tuned": t["value"], "ratio": None,
               "passed_defaults": d["passed"], "passed_tuned": t["passed"], "kind": kind, "verdict": "n/a"}
        if d["passed"] is True and t["passed"] is False:
            row["verdict"] = "lost"
            failed.append(f"target lost: {name.strip()} ({d['value']:.4g} -> {t['value']:.4g}, target "
                          f"{d.get('op', '<=')} {d['target']:g})")
        if d["value"] is not None and t["value"] is not None:
            r = _ratio(float(d["value"]), float(t["value"]))
            row["ratio"] = r
            if r > 1.0 + worse_tol:
                failed.append(f"worse by more than {100 * worse_tol:g} %: {name.strip()} ({d['value']:.4g} -> "
                              f"{t['value']:.4g}, x{r:.3g})")
                row["verdict"] = "lost" if row["verdict"] == "lost" else "worse"
            elif row["verdict"] != "lost":
                row["verdict"] = "better" if r < 1.0 else "same"
            if kind is not None and r < 1.0:
                better.append(name.strip())
        rows.append(row)
    if not better:
        failed.append("neither a peak-force nor a let-go figure is better than the defaults'")
    return {"holds": not failed, "failed": failed, "better": better, "rows": rows}


def judge(gains_path, calibration=None, *, mode: str = "cartesian", quick: bool = True, n: int = N_DEFAULT,
          seed: int = 0, progress=None) -> dict:
    """``bench feel`` (:func:`gen3jax.bench.feel.collect`) with the hand-set defaults, then with the gains file
    ``gains_path``, on the same matrix (``quick``: its 8), ``n`` draws of ``seed`` and twin (``calibration``:
    a :class:`gen3jax.calibration.file.Calibration`, None: the nominal arm); :func:`compare` of their targets.

    Returns :func:`compare`'s dict with ``"targets_only"`` (``{"holds", "failed"}`` of the targets without the
    file-rate figures, for information), ``"gains"`` (the file), ``"gains_note"`` (the rates it runs at),
    ``"bench"`` (``{"mode", "quick", "n", "seed", "calibration"}``), ``"wall_s"`` (each bench's) and the two
    target lists (``"defaults_targets"``, ``"tuned_targets"``). ``progress(which, row)``, if given, after each run.

    Raises:
      gen3jax.control.gains.GainsRateError: the file's rates are none that bench feel runs (before any run).
      ValueError, OSError: the gains file is not one (:func:`gen3jax.control.gains.load_gains`).
    """
    load_gains(gains_path)  # a bad file: its error before the first bench runs
    reports = {}
    for which, path in (("defaults", None), ("tuned", gains_path)):
        reports[which] = collect(mode, quick, path, seed, None if progress is None else
                                 (lambda row, w=which: progress(w, row)), n=n, calibration=calibration)
    rates = reports["tuned"].get("gains", {}).get("file_at_hz") or []
    out = compare(reports["defaults"]["targets"] + rate_figures(reports["defaults"]["rows"], rates),
                  reports["tuned"]["targets"] + rate_figures(reports["tuned"]["rows"], rates))
    only = compare(reports["defaults"]["targets"], reports["tuned"]["targets"])
    cal = None if calibration is None else {"arm": dict(calibration.arm), "date": str(calibration.date)}
    out.update(targets_only={"holds": only["holds"], "failed": only["failed"]}, gains=str(gains_path),
               gains_note=reports["tuned"].get("gains", {}).get("note"),
               bench={"mode": mode, "quick": bool(quick), "n": int(n), "seed": int(seed), "calibration": cal},
               wall_s={w: r["wall_s"] for w, r in reports.items()},
               defaults_targets=reports["defaults"]["targets"], tuned_targets=reports["tuned"]["targets"])
    return out


def recommend(judgement: dict, out_path, model, mode: str = "cartesian") -> pathlib.Path:
    """Write the gains file a tuning recommends to ``out_path``: the judged file's gains if the figure of merit
    holds, else the hand-set defaults of the rates that file was tuned at (its ``meta.control_rates_hz``; 1 kHz
    if it records none), each with ``meta.recommended`` saying why. Returns the path."""
    gains, meta = load_gains(judgement["gains"])
    rates = meta.get("control_rates_hz") or [1000.0]
    why = ("bench feel on the twin: no target lost, none worse by more than "
           f"{100 * WORSE_TOL:g} %, better: {', '.join(judgement['better'])}") if judgement["holds"] else \
        "the tuned file failed bench feel's figure of merit: " + "; ".join(judgement["failed"])
    if judgement["holds"]:
        keep = dict(meta, recommended=why, judged_file=judgement["gains"])
        save_gains(out_path, gains, meta=keep)
    else:
        defaults = get_law(mode).default_gains(model, 1.0 / float(rates[0]))
        save_gains(out_path, defaults, meta=dict(source=f"the hand-set {mode} defaults", control_rates_hz=rates[:1],
                                                 recommended=why, judged_file=judgement["gains"]))
    return pathlib.Path(out_path)


def _fmt(v) -> str:
    if v is None:
        return "-"
    return "inf" if math.isinf(v) else f"{v:.4g}"


def format_judgement(judgement: dict, name_width: int = 90) -> str:
    """The ratio table (one row per target: defaults, tuned, tuned / defaults, verdict) and the verdict lines."""
    b = judgement["bench"]
    twin = "the nominal arm" if b["calibration"] is None else f"the calibrated twin of {b['calibration']['arm']}"
    out = [f"bench feel on {twin} ({'quick matrix' if b['quick'] else 'matrix'}, {b['n']} draws of seed {b['seed']}):"
           f" the defaults against {judgement['gains']}"]
    if judgement.get("gains_note"):
        out.append(f"  {judgement['gains_note']}")
    out.append(f"  {'figure':<{name_width}} {'defaults':>10} {'tuned':>10} {'ratio':>7}  verdict")
    for r in judgement["rows"]:
        mark = {"peak": " *", "let_go": " *"}.get(r["kind"], "")
        out.append(f"  {r['name'][:name_width]:<{name_width}} {_fmt(r['defaults']):>10} {_fmt(r['tuned']):>10} "
                   f"{_fmt(r['ratio']):>7}  {r['verdict']}{mark}")
    out.append("  (* a peak-force or let-go figure: one of them must be better)")
    if "targets_only" in judgement:
        t = judgement["targets_only"]
        out.append(f"  (the bench's targets alone: {'hold' if t['holds'] else 'fail: ' + '; '.join(t['failed'])})")
    if judgement["holds"]:
        out.append("figure of merit holds: no target lost, none worse by more than "
                   f"{100 * WORSE_TOL:g} %, better: {'; '.join(judgement['better'])}")
    else:
        out += ["figure of merit NOT met:", *[f"  - {f}" for f in judgement["failed"]]]
    return "\n".join(out)


def judge_run(out_dir, results: dict, calibration=None, *, model, mode: str = "cartesian", n: int = N_DEFAULT,
              seed: int = 0, log=print) -> dict:
    """The end of ``gen3jax tune``: :func:`judge` of ``OUT/gains_tuned.json`` on the quick matrix and ``n`` draws,
    :func:`recommend` into ``OUT/gains_recommended.json``, the judgement into ``OUT/judge.json`` and (its verdict,
    failures and ratio rows) into ``results["judge"]`` and ``OUT/results.json``; the ratio table to ``log``.
    Returns ``results``."""
    out = pathlib.Path(out_dir)
    log(f"judging {out / 'gains_tuned.json'} against the defaults on bench feel (quick matrix, {n} draws) ...")
    judgement = judge(out / "gains_tuned.json", calibration, mode=mode, quick=True, n=n, seed=seed)
    write_text_atomic(out / "judge.json", json.dumps(json_safe(judgement), indent=1, allow_nan=False) + "\n")
    path = recommend(judgement, out / "gains_recommended.json", model, mode)
    log(format_judgement(judgement))
    log(f"recommended: {path} ({'the tuned gains' if judgement['holds'] else 'the hand-set defaults'})")
    keep = ("holds", "failed", "better", "rows", "targets_only", "bench", "wall_s")
    results["judge"] = json_safe({k: judgement[k] for k in keep})
    results["judge"]["recommended"] = "tuned" if judgement["holds"] else "defaults"
    write_results(out, results)
    return results
