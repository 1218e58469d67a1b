"""gen3jax: drag, track, teach, tune and check a Kinova Gen3 arm, simulated or real.

Each module listed in :data:`COMMAND_MODULES` adds its sub-commands (``register(subparsers)``) and
sets ``func(args) -> int`` on each; the work itself is done by library functions
(:mod:`gen3jax.sessions`, :mod:`gen3jax.tuning`, :mod:`gen3jax.verify`, :mod:`gen3jax.bench`).
Every error a user can cause ends as one line on stderr, ``gen3jax CMD: <what is wrong>``, with
exit status 2 for a usage error and 1 for a failure at run time (:mod:`gen3jax.cli.common`).
"""

from __future__ import annotations

import atexit
import importlib
import os
import sys

COMMAND_MODULES = (
    "gen3jax.cli.drag",  # demo, drag
    "gen3jax.cli.track",  # track, teach, replay
    "gen3jax.cli.tune",  # tune, recover
    "gen3jax.cli.verify",  # verify
    "gen3jax.cli.bench",  # bench dynamics | throughput | dispatch | cycle | scale | feel
    "gen3jax.cli.check",  # check (bring-up of a real arm)
    "gen3jax.cli.identify",  # identify (tool mass and centre of mass)
    "gen3jax.cli.calibrate",  # calibrate (the twin: dynamics and servo of the arm)
    "gen3jax.cli.view",  # view (the browser twin)
)

EXIT_INTERRUPTED = 130
"""Exit status after Ctrl-C (as :data:`gen3jax.cli.common.EXIT_INTERRUPTED`, which cannot be imported yet)."""

DESCRIPTION = ("Drag, track, teach, tune and check a Kinova Gen3 arm, simulated or real. "
               "Run 'gen3jax COMMAND --help' for the flags of a command.")
"""What ``gen3jax --help`` says (plain text)."""

__all__ = ["COMMAND_MODULES", "DESCRIPTION", "EXIT_INTERRUPTED", "build_parser", "main"]


def build_parser():
    """The argument parser of every sub-command (a missing module is an error, never skipped)."""
    from gen3jax.cli.common import Parser

    parser = Parser(prog="gen3jax", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


_EXIT_STATUS: list[int] = []  # the status of the process's own main(), for _exit_without_teardown


def _exit_without_teardown() -> None:
    """At exit, after every other exit handler: flush, then end the process without the interpreter's teardown
    (measured at 1.1-1.2 s after a real-arm drag: freeing JAX's and XLA's objects), so that a command ends
    well within a second of the arm's sessions closing. Only for the process's own ``main()`` (``argv`` None)."""
    if not _EXIT_STATUS:
        return
    import logging

    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can be written anyway
            pass
    os._exit(_EXIT_STATUS[-1])


def main(argv=None) -> int:
    """Run ``gen3jax`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status.

    A usage error found while parsing (printed in one line by :class:`gen3jax.cli.common.Parser`)
    returns 2, ``--help`` 0: ``main`` returns instead of exiting, so it can be called in-process. Called with
    ``argv`` None (the ``gen3jax`` command), the process ends without the interpreter's teardown once every
    exit handler has run (:func:`_exit_without_teardown`).
    """
    if argv is None:  # registered before JAX's own handlers, so it runs after them
        atexit.register(_exit_without_teardown)
    status = _main(argv)
    if argv is None:
        _EXIT_STATUS.append(status)
    return status


def _interrupted_while_starting(argv, received) -> int:
    """One line on stderr (and, with ``--json``, the JSON document) for a signal during the start-up."""
    text = f"interrupted while starting ({', '.join(received)}): nothing ran"
    print(f"gen3jax: {text}", file=sys.stderr, flush=True)
    if "--json" in (sys.argv[1:] if argv is None else argv):
        print(f'{{"start_failed": "{text}", "status": {EXIT_INTERRUPTED}}}', flush=True)
    return EXIT_INTERRUPTED


def _main(argv) -> int:
    from gen3jax.runtime.realtime import hold_signals  # light: os, signal, threading, logging

    def second(received):  # nothing has started: end now
        os._exit(_interrupted_while_starting(argv, received))

    # the imports take seconds: a signal meanwhile is recorded (never raised inside an extension's import, which
    # can abort the process) and ends the start-up once they are done; a second one ends it at once
    with hold_signals(on_second=second if argv is None else None, note=False) as startup:
        try:
            from gen3jax.cli.common import run_command
            from gen3jax.runtime.dispatch import synchronous_cpu_dispatch

            synchronous_cpu_dispatch()  # single small calls return sooner (gen3jax.runtime.dispatch)
            args = build_parser().parse_args(argv)
        except SystemExit as done:
            return done.code if isinstance(done.code, int) else (0 if done.code is None else 2)
    if startup.received:
        return _interrupted_while_starting(argv, startup.received)
    return run_command(args)

