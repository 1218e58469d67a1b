"""Which loss terms carry a tuning run's held-out mean: its hardest scenarios, term by term.

Ranks a finished run's held-out scenarios by the defaults' trajectory loss (``validation_per_scenario`` in
its ``results.json``), draws them again (the run's config, seed + 1), reruns the hardest fraction and a
seeded sample of the others in MJX on the evaluation plant (joint limits as constraints), and prints the
mean of each weighted term (:func:`gen3jax.tuning.loss.term_contributions`) per band and controller:
the defaults and the run's gains files. Run::

    python experiments/tuning_tail.py results/tuning/cartesian_gpu_feel [--hardest 0.1] [--others 60] [--speeds-only]
        [--quick] [--out DIR]

First, from the recorded losses alone (no rollout), the held-out scenarios by the mean speed of the hand's
pull (its distance over its move time, :data:`SPEED_EDGES_M_S`; 0 where nobody grips): how many, their share
of the defaults' summed loss and every controller's mean loss; ``--speeds-only`` stops there. On this
2-core machine (2026-12-23) the default bands (162 scenarios x 2500 periods) took 6 min 15 s for four
controllers, about 0.6 s per scenario and controller.
``summary.json`` (``speeds.json`` with ``--speeds-only``) goes to ``runs/experiments/tuning_tail/`` (``--out``
to change). ``--quick``: the hardest scenario and one other, the defaults and the run's ``gains_tuned.json`` only
(the test suite's size).
"""

from __future__ import annotations

import argparse
import json
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from gen3jax.control.gains import load_gains  # noqa: E402  (after float64 is switched on)
from gen3jax.model import gen3  # noqa: E402
from gen3jax.runtime.cache import enable_compilation_cache  # noqa: E402
from gen3jax.sim import mjx_rollout  # noqa: E402
from gen3jax.sim import scenarios as sim_scenarios  # noqa: E402
from gen3jax.tuning import loss as tuning_loss  # noqa: E402
from gen3jax.tuning import recovery  # noqa: E402
from gen3jax.tuning.config import TuneConfig  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent.parent / "runs" / "experiments" / "tuning_tail"
FILES = {"tuned": "gains_tuned.json", "cmaes": "gains_cmaes.json", "random_search": "gains_random.json"}
"""The run's gains files by their name in ``results.json``."""
QUICK_FILES = ("tuned",)
"""The gains files of ``--quick``."""

SPEED_EDGES_M_S = (0.0, 0.2, 0.4, 0.6, np.inf)
"""Band edges of the pull speed [m/s] (the feel benchmark's pulls: 20 cm in 1 s, 0.2 m/s on average)."""


def pull_speeds(scn: sim_scenarios.Scenarios) -> np.ndarray:
    """Mean speed of each scenario's pull [m/s], shape (B,): the hand's distance between its second and third
    knots (:func:`gen3jax.sim.scenarios.hand_knots`: the move) over their time; 0 where the hand never grips."""
    t, p = np.asarray(scn.hand.t_knots, float), np.asarray(scn.hand.W_p_knots, float)
    gripped = np.asarray(scn.hand.grip_knots, float)[:, 1] > 0
    return np.where(gripped, np.linalg.norm(p[:, 2] - p[:, 1], axis=1) / (t[:, 2] - t[:, 1]), 0.0)


def by_speed(per_scenario: dict, speeds: np.ndarray, edges=SPEED_EDGES_M_S) -> list[dict]:
    """One row per speed band ``[edges[i], edges[i + 1])`` that holds a scenario: ``band``, ``n``, ``share``
    (of the defaults' summed loss) and ``mean`` (every controller's mean loss over the band)."""
    total = float(np.sum(per_scenario["defaults"]))
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        inside = (speeds >= lo) & (speeds < hi)
        if inside.any():
            rows.append(dict(band=f"{lo:g}-{hi:g} m/s", n=int(inside.sum()),
                             share=float(np.sum(np.asarray(per_scenario["defaults"])[inside]) / total),
                             mean={k: float(np.mean(np.asarray(v)[inside])) for k, v in per_scenario.items()}))
    return rows


def bands(defaults_loss: np.ndarray, hardest: float, others: int, seed: int = 0) -> dict:
    """``{"hardest": indices, "others": indices}``: the ``hardest`` fraction of the scenarios by the defaults'
    loss (at least one) and a seeded sample of ``others`` of the rest (all of them where fewer remain)."""
    order = np.argsort(defaults_loss)
    k = max(1, round(hardest * len(order)))
    rest = order[:-k]
    sample = np.random.default_rng(seed).choice(rest, min(others, len(rest)), replace=False)
    return {"hardest": np.sort(order[-k:]), "others": np.sort(sample)}


def band_terms(model, config: TuneConfig, scn, controllers: dict, per_scenario: dict, idx, n_hard: int,
               plant) -> dict:
    """Rerun the scenarios ``scn`` (the run's held-out ones at ``idx``, the ``n_hard`` hardest first) per
    controller in MJX on ``plant``; ``{controller: {band: n, trajectory_loss, recorded, loss_<term>}}``
    (means over the band), printed as it goes."""
    summary = {}
    for name, gains in controllers.items():
        rec = recovery.rollout_records(model, config.problem.scenarios, scn, gains, config.problem.controller,
                                       backend="mjx", plant=plant)
        rec = jax.tree.map(lambda x: jnp.asarray(x, model.dtype), rec)
        terms = tuning_loss.scenario_terms(model, plant.dt, rec, scn, config.problem.scales)
        split = {k: np.asarray(v, float)
                 for k, v in tuning_loss.term_contributions(terms, config.problem.weights).items()}
        total = sum(split.values())
        recorded = np.asarray(per_scenario.get(name, [np.nan] * len(per_scenario["defaults"])), float)[idx]
        summary[name] = {}
        for band, part in (("hardest", slice(0, n_hard)), ("others", slice(n_hard, None))):
            if not len(total[part]):
                continue
            summary[name][band] = dict(n=len(total[part]), trajectory_loss=float(total[part].mean()),
                                       recorded=float(np.nanmean(recorded[part])),
                                       **{f"loss_{k}": float(v[part].mean()) for k, v in split.items()})
            row = summary[name][band]
            terms_text = ", ".join(f"{k} {row[f'loss_{k}']:.1f}" for k in tuning_loss.TRAJECTORY_TERMS)
            print(f"{name:14s} {band:8s} n={row['n']:4d}  loss {row['trajectory_loss']:8.1f} (the run recorded "
                  f"{row['recorded']:.1f})  {terms_text}")
    return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=pathlib.Path, help="a finished tuning run's folder (results.json, gains files)")
    p.add_argument("--hardest", type=float, default=0.1, help="fraction of the held-out scenarios, (0, 1]")
    p.add_argument("--others", type=int, default=60, help="scenarios sampled from the rest (>= 0)")
    p.add_argument("--speeds-only", action="store_true", help="only the table by pull speed (no rollout)")
    p.add_argument("--quick", action="store_true",
                   help="the hardest scenario and one other, the defaults and gains_tuned.json (the test suite's size)")
    p.add_argument("--out", type=pathlib.Path, default=OUT, metavar="DIR", help=f"output folder (default {OUT})")
    args = p.parse_args(argv)
    if not 0 < args.hardest <= 1 or args.others < 0:
        p.error(f"--hardest must be in (0, 1] and --others >= 0, got {args.hardest} and {args.others}")
    results_path = args.run / "results.json"
    if not results_path.is_file():
        p.error(f"{results_path}: no such file (a finished `gen3jax tune` run's folder is expected)")
    results = json.loads(results_path.read_text())
    per_scenario = results.get("validation_per_scenario")
    if not per_scenario or "defaults" not in per_scenario:
        p.error(f"{results_path}: no validation_per_scenario (a run validated in MJX is expected)")
    try:  # before the rollouts: a folder that cannot be written fails now, not after minutes
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        p.error(f"--out {args.out}: {err.strerror}")
    enable_compilation_cache()
    config, model = TuneConfig.from_dict(results["config"]), gen3()
    defaults_loss = np.asarray(per_scenario["defaults"], float)
    scn_all = sim_scenarios.sample(config.problem.scenarios, config.validation.n_val, config.problem.seed + 1, model)
    if scn_all.n != len(defaults_loss):
        p.error(f"{results_path}: {len(defaults_loss)} held-out losses, the config draws {scn_all.n} scenarios")
    speed_rows = by_speed(per_scenario, pull_speeds(scn_all))
    print("by pull speed: n, share of the defaults' summed loss, mean loss per controller")
    for row in speed_rows:
        means = ", ".join(f"{k} {v:.1f}" for k, v in row["mean"].items())
        print(f"  {row['band']:>12s} n={row['n']:4d}  share {row['share']:.3f}  {means}")
    if args.speeds_only:
        (args.out / "speeds.json").write_text(json.dumps(dict(run=str(args.run), by_speed=speed_rows), indent=1) + "\n")
        print(f"wrote {args.out / 'speeds.json'}")
        return 0
    hardest, others, files = args.hardest, args.others, FILES
    if args.quick:
        hardest, others = 1 / len(defaults_loss), 1
        files = {name: FILES[name] for name in QUICK_FILES}
        print("quick: the hardest scenario and one other; the defaults and " + ", ".join(files.values()), flush=True)
    picked = bands(defaults_loss, hardest, others)
    idx = np.concatenate([picked["hardest"], picked["others"]])
    scn = sim_scenarios.take(scn_all, idx)
    plant = mjx_rollout.make_plant(model, limits=True)
    controllers = {"defaults": config.problem.base_gains(model)}
    controllers |= {name: load_gains(args.run / f)[0] for name, f in files.items() if (args.run / f).is_file()}
    summary = band_terms(model, config, scn, controllers, per_scenario, idx, len(picked["hardest"]), plant)
    (args.out / "summary.json").write_text(json.dumps(dict(run=str(args.run), hardest=hardest,
                                                           others=others, bands=summary, by_speed=speed_rows),
                                                      indent=1) + "\n")
    print(f"wrote {args.out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
