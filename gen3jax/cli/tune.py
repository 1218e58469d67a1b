"""``gen3jax tune`` and ``gen3jax recover``: gain tuning through MJX rollouts and disturbance-recovery studies.

Flags, the config and gains files and the output folders are checked before anything is computed or
created (exit status 2): a bad config never leaves an empty output folder behind.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from gen3jax.cli.common import (
    SEED,
    CommandError,
    add_calibration_option,
    add_payload_options,
    calibration,
    command_name,
    integer,
    output_folder,
    payload,
    payload_model,
    real,
    setup,
)
from gen3jax.control.laws import DEFAULT_LAW, LAWS, get_law, law_of_gains, tunable_laws
from gen3jax.files import read_text
from gen3jax.types import Gen3jaxError

MAX_ITERATIONS = 100_000
MAX_TRAIN = 65_536
"""Largest training pool (the GPU runs of results/tuning use 1024)."""
MAX_VAL = 4096
"""Largest validation set (CPU SimArm rollouts, one at a time)."""
MAX_SCENARIOS = 65_536
"""Largest recovery study (results/gpu has one of 4096 on an H200)."""
JUDGE_DRAWS = 24
"""The judge's randomised draws by default (bench feel's default: every kind once and 7 more)."""
MAX_JUDGE_DRAWS = 1000
_CONFIG_ERRORS = (Gen3jaxError, ValueError, TypeError, KeyError, OSError)
"""What reading a config file raises for a bad file (a wrong field type reaches a constructor as TypeError)."""


def register(subparsers) -> None:
    """Add ``tune`` and ``recover`` to the ``gen3jax`` command."""
    p = subparsers.add_parser("tune", help="tune the drag gains through batched MJX rollouts",
                              description="Tune the drag gains (joint-space or Cartesian admittance) by gradient "
                                          "descent through batched MJX rollouts, against CMA-ES and a (1+1)-ES at "
                                          "equal env-steps; validate them on held-out scenarios (batched in MJX "
                                          "with joint limits, or on the CPU simulated arm).")
    p.add_argument("--config", type=pathlib.Path, default=None, metavar="FILE.json",
                   help="a tuning config (JSON, see configs/ and results/tuning/README.md); default: "
                        "configs/tune_default.json (the Cartesian law, guard included)")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/tune"), metavar="FOLDER",
                   help="output folder (gains files, checkpoint, results.json; default runs/tune)")
    p.add_argument("--iterations", type=integer(1, MAX_ITERATIONS), default=None, metavar="N",
                   help=f"override the config's gradient iterations (Adam) or evaluations (L-BFGS), 1-{MAX_ITERATIONS}")
    p.add_argument("--n-train", type=integer(1, MAX_TRAIN), default=None, metavar="N",
                   help=f"override the training pool size, 1-{MAX_TRAIN}")
    p.add_argument("--n-val", type=integer(1, MAX_VAL), default=None, metavar="N",
                   help=f"override the number of validation scenarios, 1-{MAX_VAL}")
    p.add_argument("--seed", type=SEED, default=None,
                   help="override the seed, >= 0 (validation uses seed + 1, Adam's selection pool seed + 2)")
    p.add_argument("--mode", choices=tunable_laws(), default=None,
                   help="override the config's controller: " + "; ".join(f"{n}, {get_law(n).summary}"
                                                                          for n in tunable_laws())
                        + " (with the law's default tuned fields)")
    p.add_argument("--schedule", choices=("constant", "cosine"), default=None,
                   help="override Adam's learning-rate schedule (cosine: warm-up, then cosine decay)")
    p.add_argument("--no-cmaes", action="store_true", help="skip the CMA-ES baseline")
    p.add_argument("--cmaes", action="store_true", help="run the CMA-ES baseline (the config may leave it off)")
    p.add_argument("--no-random-search", action="store_true", help="skip the (1+1)-ES baseline")
    p.add_argument("--validation", choices=("mjx", "cpu"), default=None,
                   help="override where the held-out scenarios run: batched in MJX with joint limits (curves, "
                        "worst cases, a CPU spot check) or one by one on the CPU SimArm")
    p.add_argument("--no-validate", action="store_true", help="skip the validation")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/checkpoint.json (written by the same config)")
    p.add_argument("--validate-only", action="store_true",
                   help="only validate the gains files already in OUT (a run stopped during its validation, or "
                   "tuned elsewhere) and add the result to OUT/results.json")
    p.add_argument("--curves-only", action="store_true",
                   help="only draw the convergence curves of the run in OUT again (from its results.json's traces: "
                   "each method's best theta where it changed) and its gradient_over_cmaes_env_steps")
    p.add_argument("--quick", action="store_true",
                   help="a smoke run of the pipeline, not a tuning: 2 iterations, 2 training and 1 held-out scenario "
                        "(flags given win; printed, and recorded in results.json as \"quick\": true)")
    p.add_argument("--judge", action="store_true",
                   help="end with bench feel's judge on the nominal arm too (with --calibration it runs unless "
                        "--no-judge): the quick matrix and --judge-n draws with the defaults and with the tuned "
                        "file, the ratio table, and OUT/gains_recommended.json (the tuned file only if no target "
                        "is lost, none is worse by more than 5 %%, and the peak force or the let-go is better)")
    p.add_argument("--no-judge", action="store_true", help="skip the judge that ends a run with --calibration")
    p.add_argument("--judge-n", type=integer(0, MAX_JUDGE_DRAWS), default=None, metavar="N",
                   help=f"randomised draws of the judge's benches, 0-{MAX_JUDGE_DRAWS} (default "
                        f"{JUDGE_DRAWS}; 0 with --quick)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--plant", choices=("mjx", "fused"), default="mjx",
                   help="the training rollouts' plant: mjx (mjx.step, default) or fused (gen3jax's own dynamics, "
                        "contact-free); the validation stays on MJX")
    add_payload_options(p)
    add_calibration_option(p)
    p.set_defaults(func=_tune)

    r = subparsers.add_parser("recover", help="disturbance-recovery study (pushes on the hand-held arm)",
                              description="Disturbance-recovery study: seeded pushes on the hand-held simulated arm; "
                                          "metrics, summary, plots.")
    r.add_argument("--n", type=integer(1, MAX_SCENARIOS), default=64,
                   help=f"number of scenarios, 1-{MAX_SCENARIOS} (default 64)")
    r.add_argument("--seed", type=SEED, default=0, help="seed of the scenario distribution, >= 0 (default 0)")
    r.add_argument("--mode", choices=tuple(LAWS), default=None,
                   help=f"controller (default {DEFAULT_LAW}): "
                        + "; ".join(f"{n}, {law.summary}" for n, law in LAWS.items())
                        + " (default gains of each; with --gains, the file's kind)")
    r.add_argument("--gains", type=pathlib.Path, default=None, metavar="FILE.json",
                   help="a gains file (default: hand-set defaults)")
    r.add_argument("--rollouts", choices=("mjx", "cpu"), default="mjx",
                   help="batched MJX rollouts (default) or the CPU SimArm, one scenario at a time")
    r.add_argument("--config", type=pathlib.Path, default=None, metavar="FILE.json",
                   help="JSON file whose 'scenarios' object overrides the recovery distribution")
    r.add_argument("--eps", type=real(0.0, 1.0, lo_open=True, unit="m"), default=None, metavar="M",
                   help="recovery ball radius [m], in (0, 1] (default 0.01)")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.add_argument("--plots", type=pathlib.Path, default=None, metavar="FOLDER",
                   help="write PNG plots to this folder")
    r.add_argument("--plant", choices=("mjx", "fused"), default="mjx",
                   help="the batched rollouts' plant: mjx (mjx.step, default) or fused (gen3jax's own dynamics, "
                        "contact-free); --rollouts mjx only")
    add_payload_options(r)
    add_calibration_option(r)
    r.set_defaults(func=_recover)


def _check_readable(path) -> None:
    """A missing, unreadable or binary ``--config`` file, in its own words (status 2)."""
    try:
        read_text(path, "config file")
    except (OSError, ValueError) as err:
        raise CommandError(f"--config: {err}") from None


QUICK = {"optimizer": {"iterations": 4}, "problem": {"n_train": 2}, "validation": {"n_val": 1}}
"""What ``--quick`` shrinks (a smoke run of the pipeline, not a tuning); the flags given win over it. Four
iterations: the baselines get the gradient's env-steps, and CMA-ES's smallest generation is 4 evaluations."""


def _config(args: argparse.Namespace):
    """The TuneConfig of ``--config`` (default: :data:`gen3jax.tuning.config.DEFAULT_CONFIG`) and the overriding
    flags; CommandError (status 2) for a bad one."""
    from gen3jax.tuning.config import DEFAULT_CONFIG, TuneConfig

    path = DEFAULT_CONFIG if args.config is None else args.config
    if args.config is None and not DEFAULT_CONFIG.is_file():
        raise CommandError(f"the default config {DEFAULT_CONFIG} is not there (a copy of gen3jax without configs/): "
                           "pass --config FILE.json")
    _check_readable(path)
    try:
        config = TuneConfig.from_file(path)
    except _CONFIG_ERRORS as err:
        raise CommandError(f"--config {path}: {err}") from None
    changes = {group: dict(fields) for group, fields in QUICK.items()} if args.quick else {}
    for group, field, flag in (("optimizer", "iterations", args.iterations), ("problem", "n_train", args.n_train),
                               ("validation", "n_val", args.n_val), ("problem", "seed", args.seed),
                               ("problem", "mode", args.mode), ("optimizer", "schedule", args.schedule),
                               ("validation", "backend", args.validation)):
        if flag is not None:
            changes.setdefault(group, {})[field] = flag
    if args.no_cmaes and args.cmaes:
        raise CommandError("--cmaes and --no-cmaes exclude each other")
    if args.mode is not None and get_law(args.mode) is not get_law(config.problem.mode):
        from gen3jax.tuning.params import law_spec

        changes.setdefault("problem", {})["spec"] = law_spec(args.mode)
    if args.cmaes or args.no_cmaes:
        changes.setdefault("baselines", {})["cmaes"] = bool(args.cmaes)
    if args.no_random_search:
        changes.setdefault("baselines", {})["random_search"] = False
    if args.no_validate:
        changes.setdefault("validation", {})["enabled"] = False
    try:
        return config.replace(**changes)
    except _CONFIG_ERRORS as err:
        raise CommandError(str(err)) from None


def _plant_calibration(args: argparse.Namespace, model):
    """``--calibration``'s calibration (None without it), checked that the MJX plant takes it (one line)."""
    from gen3jax.sim.mjx_rollout import PlantCalibrationError, plant_options

    cal = calibration(args)
    if cal is not None:
        try:
            plant_options(cal, model)
        except PlantCalibrationError as err:
            raise CommandError(f"--calibration {args.calibration}: {err}") from None
    return cal


def _tune(args: argparse.Namespace) -> int:
    from gen3jax.tuning.curves import recompute_curves
    from gen3jax.tuning.results import report
    from gen3jax.tuning.run import run
    from gen3jax.tuning.validate import validate_run

    only = [f for f, on in (("--resume", args.resume), ("--validate-only", args.validate_only),
                            ("--curves-only", args.curves_only)) if on]
    if len(only) > 1:
        raise CommandError(f"{' and '.join(only)} exclude each other")
    if args.judge and args.no_judge:
        raise CommandError("--judge and --no-judge exclude each other")
    out = output_folder(args.out, "--out")
    if args.curves_only and not (out / "results.json").is_file():
        raise CommandError(f"--curves-only: {out / 'results.json'} not found: run gen3jax tune --out {out} first")
    if args.validate_only and not (out / "gains_tuned.json").is_file():
        raise CommandError(f"--validate-only: {out / 'gains_tuned.json'} not found: run gen3jax tune --out {out} first")
    if args.resume and not (out / "checkpoint.json").is_file():
        raise CommandError(f"--resume: {out / 'checkpoint.json'} not found, nothing to continue (drop --resume to "
                           "start a run)")
    payload(args)  # a bad --tool / --payload-kg before anything is computed
    setup(command_name(args))  # float64: validated against the float64 CPU SimArm
    config = _config(args)
    model = payload_model(args)
    cal = _plant_calibration(args, model)
    log = (lambda *a, **k: print(*a, file=sys.stderr, **k)) if args.json else print
    if args.quick:
        log(f"--quick: a smoke run, not a tuning ({config.optimizer.iterations} iterations, {config.problem.n_train} "
            f"training and {config.validation.n_val} held-out scenarios); recorded in results.json")
    if args.validate_only:
        results = validate_run(config, out, log=log, model=model, calibration=cal)
    elif args.curves_only:
        try:
            results = recompute_curves(config, out, log=log, model=model, calibration=cal)
        except ValueError as err:
            raise CommandError(f"--curves-only: {err}") from None
    else:
        from gen3jax.tuning.checkpoint import CheckpointMismatchError

        try:
            results = run(config, out, resume=args.resume, progress=not args.json, log=log, model=model,
                          quick=args.quick, calibration=cal, plant=args.plant)
        except CheckpointMismatchError as err:  # refused before anything is computed or written
            raise CommandError(str(err)) from None
        if args.judge or (cal is not None and not args.no_judge):
            from gen3jax.bench.feel_judge import judge_run

            n = args.judge_n if args.judge_n is not None else (0 if args.quick else JUDGE_DRAWS)
            results = judge_run(out, results, cal, model=model, mode=config.problem.mode, n=n,
                                log=log)
    if args.json:
        json.dump(results, sys.stdout, indent=1, default=float)
        print()
    else:
        print(report(results))
        print(f"gains: {out / 'gains_tuned.json'} (gen3jax drag --gains ..., gen3jax bench feel --gains ...)")
        if "judge" in results:
            print(f"recommended: {out / 'gains_recommended.json'} ({results['judge']['recommended']})")
    return 0


def _recover(args: argparse.Namespace) -> int:
    if args.plant != "mjx" and args.rollouts == "cpu":
        raise CommandError(f"--plant {args.plant}: --rollouts cpu runs the SimArm's own MuJoCo step")
    if args.plots is not None:
        output_folder(args.plots, "--plots")
    payload(args)  # a bad --tool / --payload-kg before anything is computed
    setup(command_name(args))  # float64: validated against the float64 CPU SimArm
    from gen3jax.control.gains import load_gains
    from gen3jax.tuning import recovery

    dist = recovery.RECOVERY_DIST
    if args.config is not None:
        _check_readable(args.config)
        try:
            dist = recovery.dist_from_file(args.config)
        except json.JSONDecodeError as err:
            raise CommandError(f"--config {args.config}: not JSON ({err})") from None
        except _CONFIG_ERRORS as err:
            raise CommandError(f"--config {args.config}: {err}") from None
    gains, mode = None, args.mode or DEFAULT_LAW
    if args.gains is not None:
        try:
            gains, _ = load_gains(args.gains)
        except (OSError, ValueError) as err:
            raise CommandError(f"--gains: {err}") from None
        kind = law_of_gains(gains).name
        if args.mode is not None and get_law(args.mode) is not law_of_gains(gains):
            raise CommandError(f"--mode {args.mode} but {args.gains} holds {kind} gains")
        mode = kind
    eps = {} if args.eps is None else {"eps": args.eps}
    model = payload_model(args)
    cal = _plant_calibration(args, model)  # a calibration the plant cannot take: one line, before any other
    if args.rollouts == "mjx":
        from gen3jax.sim.mjx_rollout import plant_line

        print(plant_line(args.plant), file=sys.stderr)
    result = recovery.run_study(model, n=args.n, seed=args.seed, dist=dist, mode=mode, gains=gains,
                                backend=args.rollouts, calibration=cal, physics=args.plant, **eps)
    if args.plots is not None:
        for path in recovery.plots(result, args.plots):
            print(f"wrote {path}", file=sys.stderr if args.json else sys.stdout)
    if args.json:
        json.dump(result.summary, sys.stdout, indent=1)
        print()
    else:
        print(recovery.table(result))
    return 0
