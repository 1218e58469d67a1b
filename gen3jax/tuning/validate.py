"""The validation stage of a tuning run, and ``gen3jax tune --validate-only``.

``validation.backend="mjx"``: the held-out scenarios batched in MJX on the evaluation plant (joint limits as
constraints, implicitfast: :func:`gen3jax.sim.mjx_rollout.make_plant` with ``limits=True``), the convergence
curves (:mod:`gen3jax.tuning.curves`), the worst case over hand stiffness and feedback delay, then a CPU
SimArm spot check of ``validation.cpu_spot`` scenarios. ``"cpu"``: the held-out scenarios on the CPU SimArm
one at a time (:func:`gen3jax.tuning.heldout.validate_on_simarm`), the hand-set defaults, the report's P-law
and the tuned gains.
"""

from __future__ import annotations

import pathlib
import time

import jax

from gen3jax.control.gains import load_gains
from gen3jax.model import gen3
from gen3jax.tuning import heldout
from gen3jax.tuning.config import TuneConfig
from gen3jax.tuning.curves import add_curves, plot_curves
from gen3jax.tuning.results import read_json, write_results


def add_mjx_validation(config: TuneConfig, model, base, tuned: dict, results: dict, log, calibration=None) -> None:
    """Curves, figures and comparison on the MJX evaluation plant, the ratio, and the CPU spot check, into
    ``results`` (module docstring); ``base``: the hand-set defaults, ``tuned``: ``{name: gains}``;
    ``calibration``: on that calibration's twin (``model``: the calibrated arm)."""
    mode = config.problem.mode
    log(f"validating in MJX ({config.validation.n_val} held-out scenarios, joint limits as constraints) ...")
    t0 = time.perf_counter()
    val = heldout.MjxValidation(config, model, calibration=calibration)
    curve_val = val if config.curves.n_val is None else heldout.MjxValidation(config, model, config.curves.n_val)
    curve_val.plant = val.plant
    add_curves(config, curve_val, mode, base, results, log)
    figures, per, walls = {}, {}, {}
    for name, gains in {"defaults": base, **tuned}.items():
        t1 = time.perf_counter()
        figures[name], per[name] = val.figures(mode, gains)
        walls[name] = time.perf_counter() - t1
    results["validation"] = figures
    results["validation_per_scenario"] = {k: v.tolist() for k, v in per.items()}
    results["validation_groups"] = {k: v.tolist() for k, v in heldout.groups_of(val.scn).items()}
    results["comparison"] = {k: heldout.compare(figures, k) for k in figures if k != "defaults"}
    results["validation_backend"] = "mjx, joint limits as constraints (implicitfast)"
    results["validation_wall_s"] = time.perf_counter() - t0
    results["validation_rollout_wall_s"] = val.wall_s + (curve_val.wall_s if curve_val is not val else 0.0)
    results["validation_wall_s_per_controller"] = walls  # all n_val scenarios, rollouts and figures, one controller
    if config.validation.cpu_spot:
        t0 = time.perf_counter()
        k = min(config.validation.cpu_spot, val.scn.n)
        spot = {name: heldout.spot_check(config, model, val.scn, k, mode, gains, per[name],
                                         calibration=calibration)
                for name, gains in {"defaults": base, "tuned": tuned["tuned"]}.items()}
        results["cpu_spot_check"] = dict(scenarios=k, wall_s=time.perf_counter() - t0, **spot)


def add_cpu_validation(config: TuneConfig, model, controllers: dict, results: dict, log, calibration=None) -> None:
    """:func:`gen3jax.tuning.heldout.validate_on_simarm` and :func:`gen3jax.tuning.heldout.compare` into
    ``results`` (``validation``, ``comparison``)."""
    log(f"validating on the CPU SimArm ({config.validation.n_val} held-out scenarios x {len(controllers)} "
        f"controllers) ...")
    t0 = time.perf_counter()
    val = heldout.validate_on_simarm(config, model, controllers, calibration=calibration)
    results["validation"] = val
    results["comparison"] = {k: heldout.compare(val, k) for k in val if k != "defaults"}
    results["validation_wall_s"] = time.perf_counter() - t0


def validate_run(config: TuneConfig, out_dir, log=print, model=None, calibration=None) -> dict:
    """Validate the gains files a run left in ``out_dir`` (``gains_tuned.json``, and
    ``gains_random.json`` where present) as :func:`gen3jax.tuning.run.run` does, and add the result to its
    ``results.json``: for a run stopped during its validation, or tuned on one machine and
    validated on another. ``calibration``: on that calibration's twin (``model``: the calibrated arm).

    Raises:
      FileNotFoundError: the run's gains file is missing.
      ValueError: its results.json or checkpoint.json is not a JSON object.
    """
    out = pathlib.Path(out_dir)
    tuned = out / "gains_tuned.json"
    if not tuned.exists():
        raise FileNotFoundError(f"{tuned} not found: run gen3jax tune with --out {out} first")
    if (out / "results.json").exists():
        results = read_json(out / "results.json")
    else:  # stopped before results.json existed: what the checkpoint has
        doc = read_json(out / "checkpoint.json") if (out / "checkpoint.json").exists() else {}
        results = dict(config=config.to_dict(), adam=dict(losses=doc.get("losses", []), best_loss=doc.get("best_loss"),
                                                          env_steps=doc.get("env_steps"), wall_s=None))
    model = gen3() if model is None else model
    files = {"tuned": tuned, "cmaes": out / "gains_cmaes.json", "random_search": out / "gains_random.json"}
    gains = {k: load_gains(f, model.dtype)[0] for k, f in files.items() if f.exists()}
    if config.validation.backend == "mjx":
        add_mjx_validation(config, model, config.problem.base_gains(model), gains, results, log, calibration)
        if jax.process_index() == 0:
            plot_curves(results, out / "curves.png")
    else:
        add_cpu_validation(config, model, heldout.controllers_of(config, model, gains), results, log,
                           calibration)
    if jax.process_index() == 0:
        write_results(out, results)
    return results
