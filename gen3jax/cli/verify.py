"""``gen3jax verify``: the autodiff dynamics against finite differences, MuJoCo, Pinocchio, pyKinovaGen3."""

from __future__ import annotations

from gen3jax.cli.common import SEED, integer, real

MAX_STATES = 10_000
MAX_ENERGY_S = 60.0


def register(subparsers) -> None:
    """Add ``verify`` to the ``gen3jax`` command."""
    from gen3jax.model import params
    from gen3jax.verify.run import run_verify

    p = subparsers.add_parser(
        "verify", help="check the autodiff dynamics against independent references",
        description="Check the autodiff dynamics against finite differences, MuJoCo, Pinocchio and pyKinovaGen3 "
                    "on seeded random states.",
    )
    p.add_argument("--n", type=integer(1, MAX_STATES), default=20,
                   help=f"number of random states, 1-{MAX_STATES} (default 20)")
    p.add_argument("--seed", type=SEED, default=0, help="random seed, >= 0 (default 0)")
    p.add_argument("--variant", default="v12", choices=sorted(params.VARIANTS), help="parameter set (default v12)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--energy-seconds", type=real(0.0, MAX_ENERGY_S, lo_open=True, unit="s"), default=2.0,
                   metavar="S",
                   help=f"passive energy-drift simulation length [s], in (0, {MAX_ENERGY_S:g}] (default 2)")
    p.set_defaults(func=lambda a: run_verify(a.n, a.seed, a.variant, a.json, a.energy_seconds))
