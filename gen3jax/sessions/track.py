"""Interrupting a task: a waypoint task that yields to a push, holds, returns and goes on.

The interrupt machine of :mod:`gen3jax.control.interrupt` runs as the controller of the standard
runner (:func:`gen3jax.runtime.loop.run_loop`), on the simulated arm or the real one. The figures of
a run are :func:`gen3jax.runtime.metrics.track_metrics`; ``gen3jax track`` (:mod:`gen3jax.cli.track`)
prints them.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import numpy as np

from gen3jax.robot.base import SimulatedRobot
from gen3jax.runtime import metrics

TASK_POSES = ((0.7, 0.55, 3.5, -1.8, 0.4, 0.6, 2.2), (-0.5, 0.1, 2.8, -2.0, -0.4, 1.2, 1.0))


def default_task() -> np.ndarray:
    """Waypoints of the default task [rad], shape (4, 7): Home, :data:`TASK_POSES`, Home (rest to rest)."""
    from gen3jax.model import pose

    home = pose("home")
    return np.array([home, *TASK_POSES, home])


class HandPush(NamedTuple):
    """A push of the simulated hand: it grips the tool at ``t`` and presses ``force`` / K along ``direction``.

    (Not :class:`gen3jax.sim.scenarios.Push`, a force on a link of the arm.)
    """

    t: float
    """Grip time [s]."""
    force: float
    """Nominal force K |d| [N] (what the hand would exert on a rigid arm)."""
    direction: tuple = (0.0, 1.0, 0.0)
    """Push direction, world frame."""
    rise_s: float = 0.1
    """Time to press to full depth [s]."""
    hold_s: float = 0.5
    """Time held at full depth before letting go [s]."""


def _check_push(i: int, push: HandPush) -> np.ndarray:
    """The unit direction of a valid push; ValueError naming push ``i`` and its bad field."""
    u = np.asarray(push.direction, float)
    norm = float(np.linalg.norm(u)) if u.shape == (3,) and np.all(np.isfinite(u)) else 0.0
    if norm < 1e-9:
        raise ValueError(f"push_hand: push {i} direction must be a finite non-zero 3-vector, got {push.direction!r}")
    for name, ok in (("t", push.t >= 0), ("force", push.force >= 0), ("rise_s", push.rise_s > 0),
                     ("hold_s", push.hold_s >= 0)):
        value = getattr(push, name)
        if not (np.isfinite(value) and ok):
            raise ValueError(f"push_hand: push {i} {name} must be finite and {'> 0' if name == 'rise_s' else '>= 0'}, "
                             f"got {value!r}")
    return u / norm


def push_hand(W_p_grips, pushes, *, stiffness: float = 1000.0, damping: float = 30.0, dtype=None):
    """:class:`gen3jax.sim.hand.HandParams` of up to two :class:`HandPush`; ``W_p_grips`` the tool position at each
    grip, world frame [m], shape (len(pushes), 3).

    Each push is three knots (grip at the tool, pressed, let go), after a first knot not gripping;
    the table is built by :func:`gen3jax.sim.hand.hand_from_knots`.

    Raises:
      ValueError: no push or more than two, overlapping pushes, or a push with a bad field.
    """
    from gen3jax.sim import hand as hand_model

    if not 1 <= len(pushes) <= (hand_model.N_KNOTS - 1) // 3:
        raise ValueError(f"push_hand: 1 or 2 pushes, got {len(pushes)}")
    times, pos, grip = [0.0], [np.asarray(W_p_grips[0], float)], [0.0]
    for i, (p, push) in enumerate(zip(W_p_grips, pushes, strict=True)):
        d = push.force / stiffness * _check_push(i, push)
        p = np.asarray(p, float)
        times += [push.t, push.t + push.rise_s, push.t + push.rise_s + push.hold_s]
        pos += [p, p + d, p + d]
        grip += [1.0, 1.0, 0.0]
    if np.any(np.diff(times) < 0):
        raise ValueError("push_hand: pushes must not overlap")
    return hand_model.hand_from_knots(times, np.stack(pos), grip, stiffness=stiffness, damping=damping, dtype=dtype)


def _interrupt_work(model, config, params, approach: bool, backend: str, options: dict) -> dict:
    """``{"step": native flat step}`` for params of the shapes of ``params`` (:class:`NativeBuild` work)."""
    import jax

    from gen3jax import native
    from gen3jax.control import interrupt
    from gen3jax.runtime.backend import example_feedback

    fb = example_feedback(model)
    shapes = jax.eval_shape(lambda p, f: interrupt.interrupt_init(model, config, p, f, approach), params, fb)
    state = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), shapes)  # traced only: no compilation
    flat = interrupt.make_flat_step(model, config, params, state)
    return native.build({"step": (flat.step, (np.asarray(flat.p), np.asarray(flat.x), fb))}, backend=backend,
                        **options)


MAX_NATIVE_PARAMS = 6000
"""Largest packed interrupt params (numbers, the trajectory's knots most of them) that ``backend="auto"``
compiles to C: the knots are unrolled into the code, whose compile time grows faster than they do
(2026-12-20, this 2-core machine: 4313 numbers, the default ``track``, 1.5 s of gcc -Os; 9373, a teach
file of tests/test_teach.py, more than 4 minutes). Beyond it, XLA with a one-line note."""


def interrupt_controller(model, config, approach: bool = True, *, params=None, backend: str = "xla", **options):
    """A runner :class:`~gen3jax.runtime.controller.Controller` of the interrupt machine, and its trace.

    The controller runs :func:`gen3jax.control.interrupt.make_flat_step` (params and state packed into
    one vector each; the runner's ``gains`` argument is the :class:`InterruptParams`, packed at ``init``).
    The trace is a list with one ``(mode, s, signal...)`` vector per step, emptied at every ``init``;
    :func:`attach_trace` adds it to the run log.

    ``backend``: ``"xla"`` (the jitted flat step), ``"auto"`` or ``"native"`` (the flat step compiled to C
    by :mod:`gen3jax.native` in a background thread from here on, for params of the structure and
    shapes of ``params``, which these backends need; ``init`` waits for the build, and refuses params
    of other shapes with ValueError; ``"auto"`` runs XLA, with a note, for params of more than
    :data:`MAX_NATIVE_PARAMS` numbers). ``options``: for :func:`gen3jax.native.build` (``opt_level``, ...).
    """
    from jax.flatten_util import ravel_pytree

    from gen3jax import native
    from gen3jax.control import interrupt
    from gen3jax.runtime.backend import NativeBuild
    from gen3jax.runtime.controller import Controller

    native.check_backend(backend)
    init_j = interrupt.make_init(model, config)
    trace: list = []
    flat: list = []
    build = None
    if backend != "xla" and params is None:
        raise ValueError(f"interrupt_controller: backend {backend!r} needs the params (their shapes) to build")
    if backend == "auto" and ravel_pytree(params)[0].size > MAX_NATIVE_PARAMS:
        warnings.warn(f"gen3jax.sessions.track: a trajectory of {ravel_pytree(params)[0].size} numbers (more than "
                      f"{MAX_NATIVE_PARAMS}) would be unrolled into minutes of C compilation; using XLA",
                      native.NativeFallback, stacklevel=2)
        backend = "xla"
    if backend != "xla":
        build = NativeBuild(backend, functools.partial(_interrupt_work, model, config, params, approach),
                            "gen3jax-interrupt-build", **options)
        p_size = ravel_pytree(params)[0].shape

    def init(params, fb):
        trace.clear()
        state = init_j(params, fb, approach)
        if build is None:
            flat[:] = [interrupt.make_flat_step(model, config, params, state)]
            return flat[0].x
        p, x = np.asarray(ravel_pytree(params)[0]), np.asarray(ravel_pytree(state)[0])
        if p.shape != p_size:
            raise ValueError(f"interrupt_controller: params of {p.size} numbers, built for {p_size[0]}")
        flat[:] = [interrupt.FlatStep(build.result()["step"], p, x, None)]
        return x

    def step(params, x, fb):
        x, cmd, aux = flat[0].step(flat[0].p, x, fb)
        trace.append(aux)
        return x, cmd

    return Controller(config=config.controller, step=step, init=init, build=build), trace


def attach_trace(log, trace) -> None:
    """Add the trace as log arrays ``mode`` (n,), ``traj_s`` (n,) [s] and ``signal`` (n, 7), NaN-padded."""
    n = len(log)
    rows = np.full((n, 9), np.nan)
    if trace:
        rows[: min(n, len(trace))] = np.asarray(trace[:n])
    log.arrays.update(mode=rows[:, 0], traj_s=rows[:, 1], signal=rows[:, 2:])


def run_interrupt(robot, model, config, params, duration_s: float, *, approach: bool = True, realtime=False,
                  meta: dict | None = None, backend: str = "auto", controller=None, signals=None):
    """Run the interrupt machine on ``robot`` with the standard runner; returns the LoopResult (trace in the log).

    ``backend`` computes the machine's step (:func:`interrupt_controller`); ``controller``: the
    ``(controller, trace)`` of :func:`interrupt_controller` made beforehand (its build then overlaps
    what came between, the simulated arm's own), else one is made here; ``signals``: the run's
    :class:`gen3jax.runtime.realtime.Signals` (a page's stop), as ``run_loop`` takes it.
    """
    from gen3jax.runtime.loop import LoopConfig, run_loop

    controller, trace = (interrupt_controller(model, config, approach, params=params, backend=backend)
                         if controller is None else controller)
    n_phys = round(config.controller.dt / robot.dt) if isinstance(robot, SimulatedRobot) else None
    loop = LoopConfig(rate_hz=1.0 / config.controller.dt, duration_s=duration_s, realtime=realtime,
                      physics_per_cycle=n_phys)
    result = run_loop(robot, controller, params, loop, meta={"target": config.target, "signal": config.signal,
                                                             **(meta or {})}, signals=signals)
    attach_trace(result.log, trace)
    return result


def simulate_track(model, traj, pushes=(), *, config=None, duration_s=None, seed: int = 0, stiffness=1000.0,
                   params_kwargs=None, grips=None, q0=None, arm_model=None, backend: str = "auto",
                   sim_kwargs: dict | None = None):
    """The task ``traj`` on the simulated arm, starting on it, pushed by ``pushes`` (:class:`HandPush`);
    ``(result, metrics, params)``.

    Grip positions default to the reference tool position at each grip time (``grips`` overrides them).
    ``model`` is the arm the controller knows (its payload included), ``arm_model`` the one simulated
    (default ``model``); ``backend`` (``"auto"``, ``"native"``, ``"xla"``) computes the interrupt machine's
    step (:func:`interrupt_controller`) and the simulated arm (:class:`gen3jax.robot.sim_arm.SimArm`);
    ``sim_kwargs``: more SimArm arguments (a calibrated twin's).
    """
    from gen3jax import kinematics
    from gen3jax.control import interrupt, trajectory
    from gen3jax.robot.sim_arm import SimArm

    config = interrupt.InterruptConfig() if config is None else config
    params = interrupt.interrupt_params(model, config, traj, **(params_kwargs or {}))
    q0 = np.asarray(traj.q[0]) if q0 is None else q0
    if pushes:
        if grips is None:
            grips = [np.asarray(kinematics.tool_pose(model, trajectory.evaluate(traj, p.t)[0])[1]) for p in pushes]
        hand = push_hand(grips, pushes, stiffness=stiffness, dtype=model.dtype)
    else:
        hand = "none"
    controller = interrupt_controller(model, config, False, params=params, backend=backend)  # builds meanwhile
    robot = SimArm(model if arm_model is None else arm_model, q0=q0, hand=hand, seed=seed, backend=backend,
                   **(sim_kwargs or {}))
    duration_s = float(traj.t[-1]) + 1.0 if duration_s is None else duration_s
    result = run_interrupt(robot, model, config, params, duration_s, approach=False, meta={"seed": seed},
                           controller=controller)
    return result, metrics.track_metrics(model, params, result.log), params
