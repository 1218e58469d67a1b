"""``gen3jax tune`` and ``gen3jax recover``: gain tuning through MJX rollouts and disturbance-recovery studies."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from gen3jax.cli.common import CommandError, setup

SMALL_ENV = "GEN3JAX_SMALL"


def register(subparsers) -> None:
    """Add ``tune`` and ``recover`` to the ``gen3jax`` command."""
    p = subparsers.add_parser("tune", help="tune the admittance gains through batched MJX rollouts",
                              description="Tune the admittance gains by gradient descent through batched MJX rollouts; "
                              "validate on the CPU SimArm.")
    p.add_argument("--config", type=pathlib.Path, default=None,
                   help="a tuning config (JSON, see configs/ and results/tuning/README.md); default: the built-in defaults")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/tune"),
                   help="output directory (gains files, checkpoint, results.json; default runs/tune)")
    p.add_argument("--iterations", type=int, default=None, help="override the config's Adam iterations")
    p.add_argument("--n-train", type=int, default=None, help="override the training pool size")
    p.add_argument("--n-val", type=int, default=None, help="override the number of validation scenarios")
    p.add_argument("--seed", type=int, default=None, help="override the seed (validation uses seed + 1)")
    p.add_argument("--no-random-search", action="store_true", help="skip the derivative-free baseline")
    p.add_argument("--no-validate", action="store_true", help="skip the CPU SimArm validation")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.json")
    p.add_argument("--validate-only", action="store_true",
                   help="only validate the gains files already in OUT (a run stopped during its validation, or "
                   "tuned elsewhere) and add the result to OUT/results.json")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=_tune)

    r = subparsers.add_parser("recover", help="disturbance-recovery study (pushes on the hand-held arm)",
                              description="Disturbance-recovery study: seeded pushes, metrics, summary, plots.")
    r.add_argument("--n", type=int, default=64, help="number of scenarios (default 64)")
    r.add_argument("--seed", type=int, default=0, help="seed of the scenario distribution (default 0)")
    r.add_argument("--mode", choices=("admittance", "paper"), default=None,
                   help="controller: the admittance law (default) or the report's P-law (default gains of each; "
                   "with --gains, the file's kind)")
    r.add_argument("--gains", type=pathlib.Path, default=None, help="a gains file (default: hand-set defaults)")
    r.add_argument("--backend", choices=("mjx", "cpu"), default="mjx",
                   help="batched MJX rollouts (default) or the CPU SimArm, one scenario at a time")
    r.add_argument("--config", type=pathlib.Path, default=None,
                   help="JSON file whose 'scenarios' object overrides the recovery distribution")
    r.add_argument("--eps", type=float, default=None, help="recovery ball radius [m] (default 0.01)")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.add_argument("--plots", type=pathlib.Path, default=None, help="write PNG plots to this directory")
    r.set_defaults(func=_recover)




def _tune(args: argparse.Namespace) -> int:
    setup()  # float64: validated against the float64 CPU SimArm
    import dataclasses
    import os

    from gen3jax.tuning import run as tune

    config = tune.TuneConfig() if args.config is None else tune.TuneConfig.from_file(args.config)
    changes = {k: v for k, v in (("iterations", args.iterations), ("n_train", args.n_train), ("n_val", args.n_val),
                                 ("seed", args.seed)) if v is not None}
    if os.environ.get(SMALL_ENV) == "1":
        changes = {"iterations": 2, "n_train": 2, "n_val": 1, **changes}
    if args.no_random_search:
        changes["random_search"] = False
    if args.no_validate:
        changes["validate"] = False
    config = dataclasses.replace(config, **changes)
    log = (lambda *a, **k: print(*a, file=sys.stderr, **k)) if args.json else print
    if args.validate_only:
        try:
            results = tune.validate_run(config, args.out, log=log)
        except FileNotFoundError as err:
            raise CommandError(f"--validate-only: {err}") from None
    else:
        results = tune.run(config, args.out, resume=args.resume, progress=not args.json, log=log)
    if args.json:
        json.dump(results, sys.stdout, indent=1, default=float)
        print()
    else:
        print(tune.report(results))
        print(f"gains: {args.out / 'gains_tuned.json'} (gen3jax drag --gains ...)")
    return 0


def _recover(args: argparse.Namespace) -> int:
    setup()  # float64: validated against the float64 CPU SimArm
    from gen3jax.control.gains import load_gains
    from gen3jax.model import gen3
    from gen3jax.tuning import recovery as recover
    from gen3jax.tuning.metrics import EPS_M

    dist = recover.RECOVERY_DIST if args.config is None else recover.dist_from_file(args.config)
    gains, mode = None, args.mode or "admittance"
    if args.gains is not None:
        gains, _ = load_gains(args.gains)
        kind = "paper" if type(gains).__name__ == "PaperGains" else "admittance"
        if args.mode not in (None, kind):
            raise CommandError(f"--mode {args.mode} but {args.gains} holds {kind} gains")
        mode = kind
    result = recover.run_study(gen3(), n=args.n, seed=args.seed, dist=dist, mode=mode, gains=gains,
                               backend=args.backend, eps=EPS_M if args.eps is None else args.eps)
    if args.plots is not None:
        for path in recover.plots(result, args.plots):
            print(f"wrote {path}", file=sys.stderr if args.json else sys.stdout)
    if args.json:
        json.dump(result.summary, sys.stdout, indent=1)
        print()
    else:
        print(recover.table(result))
    return 0
