"""What every command shares: the parser that reports in one line, the setup, errors and output.

A usage error (a bad flag, a bad value, an unreadable input file) is reported before anything runs
as ``gen3jax CMD: <what is wrong and what is allowed>`` with exit status 2; a failure while running
(the arm refused, a file could not be written) as the same one line with exit status 1. No command
prints a traceback for an error a user can cause.
"""

from __future__ import annotations

import argparse
import json
import sys

from gen3jax.types import Gen3jaxError

EXIT_USAGE = 2
EXIT_FAILURE = 1


class CommandError(Gen3jaxError):
    """An error a command reports in one line; ``status`` is its exit status (2: usage, 1: run time)."""

    def __init__(self, message: str, status: int = EXIT_USAGE):
        super().__init__(message)
        self.status = status


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line: ``gen3jax CMD: message`` (exit status 2)."""

    def error(self, message: str):
        print(f"{self.prog}: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def command_name(args) -> str:
    """``gen3jax CMD`` (``gen3jax bench NAME`` for a benchmark) of parsed ``args``."""
    name = getattr(args, "command", None) or ""
    if name == "bench" and getattr(args, "bench_command", None):
        name = f"bench {args.bench_command}"
    return f"gen3jax {name}".strip()


def run_command(args) -> int:
    """Call ``args.func(args)``; an error a user can cause becomes one line on stderr and its status."""
    try:
        return int(args.func(args) or 0)
    except CommandError as err:
        print(f"{command_name(args)}: {err}", file=sys.stderr)
        return err.status
    except (Gen3jaxError, ValueError, OSError) as err:
        print(f"{command_name(args)}: {err}", file=sys.stderr)
        return EXIT_FAILURE


def setup() -> None:
    """Float64 on and the persistent compilation cache (optional: a warning if it cannot be used)."""
    import gen3jax
    from gen3jax.runtime.cache import enable_compilation_cache

    enable_compilation_cache()
    gen3jax.enable_float64()


def print_json(report: dict) -> None:
    """One JSON object on stdout (NaN and inf as null), nothing else."""
    from gen3jax.files import json_safe

    print(json.dumps(json_safe(report), allow_nan=False))
