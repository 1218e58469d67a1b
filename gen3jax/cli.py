"""The ``gen3jax`` command: one sub-command per job, each registered by the module that owns it.

A module listed in ``_COMMAND_MODULES`` exposes ``register(subparsers)``, which adds its
sub-parsers and sets ``func(args) -> int`` (the exit status) on each. CPU computations are
dispatched synchronously (:mod:`gen3jax.runtime.dispatch`).
"""

from __future__ import annotations

import argparse
import importlib
import sys

_COMMAND_MODULES = (
    "gen3jax.verify.cli",  # verify
    "gen3jax.bench.cli",  # bench dynamics | cycle | scale
    "gen3jax.runtime.cli",  # demo, drag
    "gen3jax.control.cli",  # track, teach, replay
    "gen3jax.tune_cli",  # tune, recover
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gen3jax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name == name:  # not built yet in this checkout
                continue
            raise
        module.register(sub)
    return parser


def main(argv=None) -> int:
    from gen3jax.runtime.dispatch import synchronous_cpu_dispatch

    synchronous_cpu_dispatch()  # single small calls return sooner (gen3jax.runtime.dispatch)
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
