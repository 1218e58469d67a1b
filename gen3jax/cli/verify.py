"""``gen3jax verify``: the autodiff dynamics against finite differences, MuJoCo, Pinocchio, pyKinovaGen3."""

from __future__ import annotations

from gen3jax.cli.common import CommandError


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise CommandError(f"--n must be a positive integer, got {text!r}")
    return value


def register(subparsers) -> None:
    """Add ``verify`` to the ``gen3jax`` command."""
    from gen3jax.model import params
    from gen3jax.verify.run import run_verify

    p = subparsers.add_parser(
        "verify", help="check the autodiff dynamics against independent references", description=__doc__.splitlines()[0]
    )
    p.add_argument("--n", type=_positive_int, default=20, help="number of random states (default 20)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--variant", default="v12", choices=sorted(params.VARIANTS), help="parameter set (default v12)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument(
        "--energy-seconds", type=float, default=2.0, help="passive energy-drift simulation length [s] (default 2)"
    )
    p.set_defaults(func=lambda a: run_verify(a.n, a.seed, a.variant, a.json, a.energy_seconds))
