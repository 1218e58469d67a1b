"""Disturbance-recovery study: every drag law with its default gains and (optionally) a tuned gains file.

Each controller meets the same seeded pushes on the hand-held arm (``gen3jax.tuning.recovery``): batched
MJX rollouts, per-scenario metrics, a summary table, plots (recovery time vs push magnitude,
histograms) per controller and one comparison JSON. The laws are those of ``gen3jax drag``
(:data:`gen3jax.sessions.drag.MODES`, the Cartesian admittance first, the default); a gains file runs
under the law its kind names (:func:`gen3jax.control.gains.load_gains`). Run::

    python experiments/recovery_study.py --n 64 --seed 0 [--gains results/tuning/cartesian_gpu_feel/gains_tuned.json]

Plots and ``summary.json`` go to ``runs/experiments/recovery/`` (``--out`` to change).
``--quick``: 2 scenarios of 1 s (the test suite's size).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

from gen3jax.control.gains import load_gains  # noqa: E402
from gen3jax.control.laws import law_of_gains  # noqa: E402
from gen3jax.model import gen3  # noqa: E402
from gen3jax.runtime.cache import enable_compilation_cache  # noqa: E402
from gen3jax.sessions.drag import MODES  # noqa: E402
from gen3jax.tuning import recovery as recover  # noqa: E402  (after float64 is switched on)

OUT = pathlib.Path(__file__).resolve().parent.parent / "runs" / "experiments" / "recovery"
QUICK_N = 2
"""Scenarios of ``--quick``."""
QUICK_HORIZON_S = 1.0
"""Their length [s] (the default distribution's pushes end by 0.7 s)."""


def controllers(gains_file: pathlib.Path | None) -> dict:
    """``{name: (law, gains)}``: each law with its defaults (gains None), then ``"tuned"``, the file's."""
    out = {mode: (mode, None) for mode in MODES}
    if gains_file is not None:
        gains, _ = load_gains(gains_file)
        out["tuned"] = (law_of_gains(gains).name, gains)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=None, help=f"scenarios (default 64; {QUICK_N} with --quick)")
    p.add_argument("--quick", action="store_true",
                   help=f"{QUICK_N} scenarios of {QUICK_HORIZON_S:g} s (the test suite's size)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gains", type=pathlib.Path, default=None, help="tuned gains file to add to the comparison")
    p.add_argument("--rollouts", choices=("mjx", "cpu"), default="mjx")
    p.add_argument("--out", type=pathlib.Path, default=OUT, metavar="DIR", help=f"output folder (default {OUT})")
    args = p.parse_args(argv)
    n = args.n if args.n is not None else QUICK_N if args.quick else 64
    if n < 1:
        p.error(f"--n must be >= 1, got {n}")
    try:
        chosen = controllers(args.gains)
    except (OSError, ValueError) as err:
        p.error(f"--gains: {err}")
    dist = recover.RECOVERY_DIST
    if args.quick:
        dist = dataclasses.replace(dist, horizon_s=QUICK_HORIZON_S)
    print(f"{n} scenarios of {dist.horizon_s:g} s, seed {args.seed}, {args.rollouts} rollouts"
          + (" (quick)" if args.quick else ""), flush=True)
    enable_compilation_cache()
    model = gen3()
    summaries = {}
    for name, (mode, gains) in chosen.items():
        result = recover.run_study(model, n=n, seed=args.seed, dist=dist, mode=mode, gains=gains,
                                   backend=args.rollouts)
        print(f"== {name} ({mode})")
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
