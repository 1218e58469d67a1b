"""Disturbance-recovery study: the hand-set admittance gains, the report's P-law and (optionally) tuned gains.

Each controller meets the same seeded pushes on the hand-held arm (``gen3jax.tuning.recovery``): batched
MJX rollouts, per-scenario metrics, a summary table, plots (recovery time vs push magnitude,
histograms) per controller and one comparison JSON. Run::

    python experiments/recovery_study.py --n 64 --seed 0 [--gains results/tuning/default/gains_tuned.json]

Plots and ``summary.json`` go to ``runs/experiments/recovery/`` (``--out`` to change).
``GEN3JAX_SMALL=1`` runs 4 scenarios.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

from gen3jax.control.gains import load_gains  # noqa: E402
from gen3jax.model import gen3  # noqa: E402
from gen3jax.runtime.cache import enable_compilation_cache  # noqa: E402
from gen3jax.tuning import recovery as recover  # noqa: E402  (after float64 is switched on)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=4 if os.environ.get("GEN3JAX_SMALL") == "1" else 64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gains", type=pathlib.Path, default=None, help="tuned gains file to add to the comparison")
    p.add_argument("--rollouts", choices=("mjx", "cpu"), default="mjx")
    p.add_argument("--out", type=pathlib.Path,
                   default=pathlib.Path(__file__).resolve().parent.parent / "runs" / "experiments" / "recovery")
    args = p.parse_args(argv)
    enable_compilation_cache()
    model = gen3()
    controllers = {"defaults": ("admittance", None), "paper": ("paper", None)}
    if args.gains is not None:
        gains, _ = load_gains(args.gains)
        controllers["tuned"] = ("paper" if type(gains).__name__ == "PaperGains" else "admittance", gains)
    summaries = {}
    for name, (mode, gains) in controllers.items():
        result = recover.run_study(model, n=args.n, seed=args.seed, mode=mode, gains=gains, backend=args.rollouts)
        print(f"== {name}")
        print(recover.table(result, rows=5))
        for path in recover.plots(result, args.out / name):
            print(f"wrote {path}")
        summaries[name] = result.summary
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").write_text(json.dumps(summaries, indent=1) + "\n")
    print(f"wrote {args.out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
