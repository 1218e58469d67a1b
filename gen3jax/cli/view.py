"""``gen3jax view [--port P]``: the browser twin, the simulated arm in real time, dragged with the mouse;
``gen3jax view RUN.npz``: a run log played in 3D with a time slider, force and speed plotted beside it.

One line with the page's address once it is served, then the page runs until Ctrl-C (or SIGTERM): the loop
stops the arm, the page closes and one line per run says its cycles and overruns. The work is
:func:`gen3jax.view.page.run_page`; viser is optional (``pip install "gen3jax[view]"``).
"""

from __future__ import annotations

import sys

from gen3jax.cli.common import EXIT_FAILURE, CommandError, add_backend_option, command_name, integer, setup
from gen3jax.control.laws import DEFAULT_LAW, LAWS
from gen3jax.runtime.realtime import MAX_REALTIME_PRIORITY

DEFAULT_PRIORITY = 10
"""``--realtime-priority`` of the view's loop (modest: below the kernel's own real-time threads). Measured on the
2-core machine at load 7-10: overruns 0.16 % under SCHED_FIFO 20 against 45 % without, 10 s at 1 kHz."""
VIEW_RATES = ("1000", "40", "20", "10")
"""The control rates ``--rate`` takes [Hz] (:data:`gen3jax.view.twin.RATES_HZ`)."""


def run_view(args) -> int:
    """``gen3jax view``."""
    try:
        import viser  # noqa: F401 (only whether it is installed)
    except ImportError:
        raise CommandError('the browser view needs viser: pip install "gen3jax[view]"', EXIT_FAILURE) from None
    from gen3jax.view.live import page_url
    from gen3jax.view.page import run_page
    from gen3jax.view.replay import ReplayError
    from gen3jax.view.twin import TwinError, TwinSettings

    name = command_name(args)
    setup(name)
    pixel_ratio = {} if args.pixel_ratio is None else {"pixel_ratio": args.pixel_ratio}  # else the page's default
    try:
        page_url(args.host, args.port, **pixel_ratio)  # a bad ratio: one line, before anything starts
    except ValueError as err:
        raise CommandError(f"--pixel-ratio: {err}") from None
    try:
        settings = TwinSettings(law=args.mode, rate_hz=float(args.rate), gains_path=args.gains, seed=args.seed,
                                backend=args.backend, realtime_priority=args.realtime_priority or None)
        report = run_page(settings, host=args.host, port=args.port,
                          ready=lambda url: print(f"{name}: {url} (Ctrl-C to stop)", flush=True),
                          notify=lambda line: print(f"{name}: {line}", file=sys.stderr, flush=True),
                          replay=args.log, **pixel_ratio)
    except (TwinError, ReplayError) as err:
        raise CommandError(str(err)) from None
    except OSError as err:
        raise CommandError(f"cannot serve on {args.host}:{args.port}: {err}", EXIT_FAILURE) from None
    for run in report["runs"]:
        print(f"{name}: ran {run['law']} at {run['rate_hz']:g} Hz: {run['cycles']} cycles, "
              f"overruns {run['overrun_pct']:.2f} %, p99 {run['p99_us']:.0f} us")
    return 0


def add_watch_options(p) -> None:
    """``--view``, ``--view-port``, ``--view-host`` of a command that runs the real arm (drag, teach, track,
    replay)."""
    p.add_argument("--view", action="store_true",
                   help="with --robot: watch the arm live in a browser page (measured arm, the model's prediction, "
                        "hand force, limits, guard, zeroing, cycle time, a stop button; needs gen3jax[view])")
    p.add_argument("--view-port", type=integer(0, 65535), default=8080, metavar="P",
                   help="--view: TCP port (default 8080; taken, the next free one; 0: any free one)")
    p.add_argument("--view-host", default="127.0.0.1", metavar="ADDR",
                   help="--view: address to serve on (default 127.0.0.1; 0.0.0.0 for the lab network)")


def check_watch_args(args) -> None:
    """CommandError (status 2, before anything runs) for ``--view`` without ``--robot``."""
    if getattr(args, "view", False) and args.robot is None:
        raise CommandError("--view watches the real arm (--robot IP); the simulated one: gen3jax view")


def open_watch_page(args, dt: float, output: str):
    """The page of ``--view`` (:func:`gen3jax.view.watch_page.serve_watch`), served before any motion; None
    without ``--view``. Its one line (the address) goes to stderr.

    Raises:
      CommandError: ``--view`` without ``--robot``, viser missing, or the address cannot be bound (status 1:
        the arm never started).
    """
    if not getattr(args, "view", False):
        return None
    check_watch_args(args)
    name = command_name(args)
    try:
        from gen3jax.view.watch_page import serve_watch
    except ImportError as err:
        raise CommandError(f'--view: the browser view needs viser: pip install "gen3jax[view]" ({err})',
                           EXIT_FAILURE) from None
    from gen3jax.view.watch import ArmWatch

    try:
        page = serve_watch(ArmWatch(dt, output), host=args.view_host, port=args.view_port)
    except OSError as err:
        raise CommandError(f"--view: cannot serve on {args.view_host}:{args.view_port}: {err}", EXIT_FAILURE) \
            from None
    print(f"{name}: watching the arm at {page.url} (the page can stop it, never move it)", file=sys.stderr,
          flush=True)
    return page


def guide_watched(args, robot, model, mode: str, *, dt: float, output: str, **guide_kwargs):
    """:func:`gen3jax.sessions.drag.guide` of ``robot`` at period ``dt`` [s], with ``--view``'s page around it
    (served before any motion, closed after; the run's stop is the page's); without ``--view``, ``guide`` as is.

    Raises:
      CommandError: the page cannot be served (:func:`open_watch_page`; the arm never started).
    """
    from gen3jax.sessions.drag import drag_controller, guide

    page = open_watch_page(args, dt, output)
    if page is None:
        return guide(robot, model, mode, rate_hz=1.0 / dt, output=output, **guide_kwargs)
    try:
        controller = page.watch.wrap(drag_controller(model, mode, dt=dt, output=output,
                                                     backend=guide_kwargs.get("backend", "auto")))
        result = guide(robot, model, mode, rate_hz=1.0 / dt, output=output, controller=controller,
                       signals=page.watch.signals, **guide_kwargs)
        page.watch.done(result.stop_reason)
        return result
    finally:
        page.close()


def interrupt_watched(args, robot, model, config, params, duration_s: float, *, meta: dict):
    """:func:`gen3jax.sessions.track.run_interrupt` (track, replay) of ``robot``, with ``--view``'s page around it
    (served before any motion, closed after; the run's stop is the page's); without ``--view``, as is.

    Raises:
      CommandError: the page cannot be served (:func:`open_watch_page`; the arm never started).
    """
    from gen3jax.sessions.track import interrupt_controller, run_interrupt

    dt = float(config.controller.dt)
    page = open_watch_page(args, dt, config.controller.output)
    if page is None:
        return run_interrupt(robot, model, config, params, duration_s, realtime=True, meta=meta,
                             backend=args.backend)
    try:
        controller, trace = interrupt_controller(model, config, True, params=params, backend=args.backend)
        result = run_interrupt(robot, model, config, params, duration_s, realtime=True, meta=meta,
                               backend=args.backend, controller=(page.watch.wrap(controller), trace),
                               signals=page.watch.signals)
        page.watch.done(result.stop_reason)
        return result
    finally:
        page.close()


def register(subparsers) -> None:
    """Add ``view`` to the ``gen3jax`` command."""
    p = subparsers.add_parser(
        "view", help="the browser twin: drag the simulated arm with the mouse (needs gen3jax[view])",
        description="Serve a web page with the simulated arm running in real time: drag the handle at the tool, "
                    "a virtual hand pulls the arm through the admittance. Prints one line with the address.")
    p.add_argument("log", nargs="?", metavar="RUN.npz",
                   help="a run log (gen3jax drag --log, demo --log) to play in 3D with a time slider instead")
    p.add_argument("--port", type=integer(1, 65535), default=8080,
                   help="TCP port (default 8080; taken, the next free one: the line printed says which)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1, this machine only; 0.0.0.0 for the lab network)")
    p.add_argument("--mode", choices=tuple(LAWS), default=DEFAULT_LAW, help=f"control law (default {DEFAULT_LAW})")
    p.add_argument("--rate", choices=VIEW_RATES, default="1000", help="control rate [Hz] (default 1000)")
    p.add_argument("--gains", metavar="FILE", help="gains file (JSON, as gen3jax tune writes) of the chosen mode")
    p.add_argument("--seed", type=integer(0, 2**31 - 1), default=0, help="sensor-noise seed (default 0)")
    p.add_argument("--realtime-priority", type=integer(0, MAX_REALTIME_PRIORITY), default=DEFAULT_PRIORITY,
                   metavar="N",
                   help="the simulated arm's loop thread under SCHED_FIFO at priority N in [1, 98], the page's "
                        "threads at N-1, 0: off (default "
                        f"{DEFAULT_PRIORITY}: the page and a busy machine then leave the 1 kHz loop on time; where "
                        "not permitted it runs normally, with one note)")
    p.add_argument("--pixel-ratio", type=float, default=None, metavar="R",
                   help="pixels the browser draws per CSS pixel of the 3D view, in [0.25, 4], put in the printed "
                        "address (default 0.5, gen3jax.view.live.PIXEL_RATIO: a quarter of the pixels, for a browser "
                        "without a GPU; 1: full resolution; 2: a high-density screen's)")
    add_backend_option(p)
    p.set_defaults(func=run_view)
