"""The convergence curves of a tuning run: each method's held-out validation loss against the env-steps it
spent (its best theta so far where it changed), ``gradient_over_cmaes_env_steps``, and ``curves.png``.
"""

from __future__ import annotations

import json
import math
import pathlib
import time

import jax

from gen3jax.model import gen3
from gen3jax.tuning import heldout, params
from gen3jax.tuning.config import GRADIENT_LABELS, TuneConfig
from gen3jax.tuning.results import read_json, write_results


def env_steps_to_reach(curve: list, target: float):
    """The env-steps of the first point of ``curve`` (``[[env_steps, loss], ...]``) at or below ``target``;
    None if none."""
    for steps, value in curve:
        if value <= target:
            return steps
    return None


def gradient_over_cmaes(results: dict):
    """``gradient_over_cmaes_env_steps``: env-steps the gradient's validation curve needs to reach CMA-ES's best
    validation loss, over the env-steps CMA-ES needed for it; None without both curves, ``inf`` if the gradient
    never reaches it; also None where CMA-ES found nothing better than the curves' common start (theta = 0
    at 0 env-steps, the defaults): there is no best of its own to reach (and the defaults reach it at 0)."""
    curves = results.get("curves", {})
    start = [v for s, v in curves.get("cmaes", []) if s == 0]
    adam = [p for p in curves.get("adam", []) if p[0] > 0]
    cmaes = [p for p in curves.get("cmaes", []) if p[0] > 0]
    if not adam or not cmaes:
        return None
    best = min(v for _, v in cmaes)
    if start and best >= start[0]:
        return None
    cm = env_steps_to_reach(cmaes, best)
    ad = env_steps_to_reach(adam, best)
    return math.inf if ad is None else ad / cm


def curve_points(trace: list, k: int) -> list[int]:
    """Indices into an optimiser's trace (``[(env_steps, best theta so far), ...]``) where its best theta
    changed, the first entry included: up to ``k`` of them (evenly spaced, the last change included, where
    there are more), so that a best-so-far curve is exact between its points."""
    changes = [i for i in range(len(trace)) if i == 0 or trace[i][1] != trace[i - 1][1]]
    if len(changes) <= max(1, k):
        return changes
    if k <= 1:
        return changes[-1:]
    return sorted({changes[round(i * (len(changes) - 1) / (k - 1))] for i in range(k)})


def _curve(config: TuneConfig, val: heldout.MjxValidation, mode: str, base, trace: list, log, seen: dict) -> list:
    """``[[env_steps, validation loss], ...]`` of an optimiser's best theta so far: theta = 0 at 0 env-steps,
    then at :func:`curve_points` (``curves.points`` of the config), then the trace's last env-steps with the
    last point's loss. ``seen``: losses by theta (JSON text), shared by the methods: a theta is evaluated once."""
    theta0 = params.theta_to_json(config.problem.spec.init(val.model.dtype))
    points = [(0, theta0)] + [trace[i] for i in curve_points(trace, max(1, config.curves.points))] if trace else []
    out = []
    for steps, theta_json in points:
        key = json.dumps(theta_json, sort_keys=True)
        if key not in seen:
            theta = params.theta_from_json(config.problem.spec, theta_json, val.model.dtype)
            seen[key] = val.loss(mode, params.checked_gains(config.problem.spec, base, theta))
        out.append([int(steps), seen[key]])
    if trace and out and int(trace[-1][0]) > out[-1][0]:
        out.append([int(trace[-1][0]), out[-1][1]])
    log(f"  curve: {', '.join(f'{s}: {v:.4g}' for s, v in out)}")
    return out


def add_curves(config: TuneConfig, curve_val: heldout.MjxValidation, mode: str, base, results: dict, log) -> None:
    """``curves`` (every method with a trace in ``results``), ``curve_scenarios`` and
    ``gradient_over_cmaes_env_steps`` into ``results``."""
    results["curves"], seen = {}, {}
    for name in ("adam", "cmaes", "random_search"):
        trace = results.get(name, {}).get("trace", [])
        if config.curves.points and trace:
            log(f"  {name}:")
            results["curves"][name] = _curve(config, curve_val, mode, base, trace, log, seen)
    results["curve_scenarios"] = curve_val.scn.n
    results["gradient_over_cmaes_env_steps"] = gradient_over_cmaes(results)


def recompute_curves(config: TuneConfig, out_dir, log=print, model=None, calibration=None) -> dict:
    """The convergence curves (:func:`_curve`) and ``gradient_over_cmaes_env_steps`` of a finished run in
    ``out_dir`` again, from the traces in its ``results.json``, on the config's ``curves.n_val`` held-out
    scenarios; the rest of ``results.json`` (the validation included) is kept. ``gen3jax tune
    --curves-only``.

    Raises:
      FileNotFoundError: no ``results.json`` in ``out_dir``.
      ValueError: it is not a JSON object, or holds no trace.
    """
    out = pathlib.Path(out_dir)
    if not (out / "results.json").exists():
        raise FileNotFoundError(f"{out / 'results.json'} not found: run gen3jax tune --out {out} first")
    results = read_json(out / "results.json")
    if not any(results.get(k, {}).get("trace") for k in ("adam", "cmaes", "random_search")):
        raise ValueError(f"{out / 'results.json'} holds no optimiser trace to draw curves from")
    model = gen3() if model is None else model
    mode = config.problem.mode
    log(f"convergence curves in MJX ({config.curves.n_val or config.validation.n_val} held-out scenarios) ...")
    t0 = time.perf_counter()
    add_curves(config, heldout.MjxValidation(config, model, config.curves.n_val, calibration), mode,
               config.problem.base_gains(model), results, log)
    results["curves_wall_s"] = time.perf_counter() - t0
    if jax.process_index() == 0:
        plot_curves(results, out / "curves.png")
        write_results(out, results)
    return results


def plot_curves(results: dict, path) -> pathlib.Path:
    """Validation loss against env-steps of every method (one PNG), with Adam's returned iterate where a
    selection pool picked it (``adam.selection``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    gradient = GRADIENT_LABELS.get(results.get("adam", {}).get("optimizer", "adam"), "Adam")
    labels = {"adam": f"{gradient} (gradient)", "cmaes": "CMA-ES", "random_search": "(1+1)-ES"}
    for name, curve in results.get("curves", {}).items():
        x, y = zip(*curve, strict=True)
        ax.plot(x, y, marker="o", label=labels.get(name, name))
    sel, adam, val = results.get("adam", {}).get("selection"), results.get("adam", {}), results.get("validation", {})
    if sel and "tuned" in val and adam.get("losses"):  # the returned iterate (its env-steps: iterations spent)
        ax.plot([sel["chosen"] * adam["env_steps"] / len(adam["losses"])], [val["tuned"]["trajectory_loss"]], "*",
                ms=14, color="C0", label=f"{gradient}, returned (selection pool)")
    if "validation" in results and "defaults" in results["validation"]:
        ax.axhline(results["validation"]["defaults"]["trajectory_loss"], color="gray", ls="--", label="defaults")
    ax.set(xlabel="env-steps (scenario x 1 ms periods)", ylabel="held-out validation loss",
           title="Convergence at equal env-steps")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    path = pathlib.Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
