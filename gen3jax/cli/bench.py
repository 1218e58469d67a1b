"""``gen3jax bench NAME``: benchmarks are commands, not tests.

Each module of :data:`SUBCOMMANDS` (in :mod:`gen3jax.bench`) has a docstring whose first line is
the sub-command's help, ``add_arguments(parser)`` and ``run(args) -> int`` (the exit status).
"""

from __future__ import annotations

import importlib

SUBCOMMANDS = {
    "dynamics": "gen3jax.bench.dynamics",  # latency, throughput, compile and start-up of the dynamics
    "cycle": "gen3jax.bench.cycle",  # the admittance control cycle
    "scale": "gen3jax.bench.scale",  # batched rollouts at scale
    "throughput": "gen3jax.bench.throughput",  # batched dynamics states/s on the default device
    "dispatch": "gen3jax.bench.dispatch",  # asynchronous against synchronous CPU dispatch
}


def available() -> dict:
    """Sub-command name -> imported module (an import error is raised, never hidden)."""
    return {name: importlib.import_module(module) for name, module in SUBCOMMANDS.items()}


def register(subparsers) -> None:
    """Add ``bench`` and its sub-commands to the ``gen3jax`` command."""
    bench = subparsers.add_parser(
        "bench", help="benchmarks (CPU latency, throughput, start-up)", description=__doc__.splitlines()[0]
    )
    sub = bench.add_subparsers(dest="bench_command", required=True)
    for name, module in available().items():
        doc = (module.__doc__ or name).strip().splitlines()[0]
        p = sub.add_parser(name, help=doc, description=doc)
        module.add_arguments(p)
        p.set_defaults(func=module.run)
