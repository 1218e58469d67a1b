"""``gen3jax bench dynamics | cycle | scale``: benchmarks are commands, not tests.

How a benchmark plugs in (the hook): add its module name to :data:`SUBCOMMANDS`. The module
exposes

- a docstring whose first line is the sub-command's help,
- ``add_arguments(parser)``, which adds its options to the sub-parser, and
- ``run(args) -> int``, the exit status.

A listed module that is not in this checkout yet (``bench/cycle.py``, ``bench/scale.py`` are
written later) is left out of ``--help``; nothing else needs to change when it arrives.
"""

from __future__ import annotations

import importlib
import importlib.util

SUBCOMMANDS = {
    "dynamics": "gen3jax.bench.dynamics",  # latency, throughput, compile and start-up of the dynamics
    "cycle": "gen3jax.bench.cycle",  # the admittance control cycle (bench/cycle.py)
    "scale": "gen3jax.bench.scale",  # batched rollouts at scale (bench/scale.py)
    "throughput": "gen3jax.bench.throughput",  # batched dynamics states/s on the default device
    "dispatch": "gen3jax.bench.dispatch",  # asynchronous against synchronous CPU dispatch
}


def available() -> dict:
    """Sub-command name -> imported module, for the listed modules present in this checkout."""
    out = {}
    for name, module in SUBCOMMANDS.items():
        if importlib.util.find_spec(module) is not None:
            out[name] = importlib.import_module(module)
    return out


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
