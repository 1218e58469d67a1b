"""Guide and repeat: record a guided motion into a teach file, and replay one, interruptibly.

Recording is a drag session (:mod:`gen3jax.sessions.drag`) whose log is processed and saved by
:mod:`gen3jax.control.teach`; replaying runs the interrupt machine on the file's trajectory
(:mod:`gen3jax.sessions.track`) after an approach move. ``gen3jax teach`` and ``gen3jax replay``
(:mod:`gen3jax.cli.track`) print the reports.
"""

from __future__ import annotations

import numpy as np

from gen3jax.runtime import metrics
from gen3jax.sessions.track import interrupt_controller, push_hand, run_interrupt


def save_recording(model, log, path, source: dict) -> dict:
    """Process a guided run's log into a teach file at ``path`` (written atomically); returns the report
    (file, samples, timing). Nothing is written when the processing fails.

    Raises:
      ValueError: a recording that cannot be processed (too short, no motion).
    """
    from gen3jax.control import teach, trajectory

    config = teach.ProcessConfig()
    _, arrays, info = teach.process(model, teach.recording_from_log(log), trajectory.limits(model), config)
    written = teach.save_teach(path, model, arrays, info, config, {"source": source})
    return {"file": str(written), "samples": len(arrays["t"]),
            "recorded_s": float(log.arrays["t"][-1] - log.arrays["t"][0]), **info}


def simulate_replay(model, path, speed: float = 1.0, *, config=None, seed: int = 0, q0="home", pushes=(),
                    grips=None, tail_s: float = 1.0, arm_model=None, backend: str = "auto",
                    sim_kwargs: dict | None = None):
    """Replay a teach file on the simulated arm (approach move first); ``(result, report, params)``.

    ``pushes`` need ``grips``, the tool positions at their grip times (e.g. from an undisturbed replay).
    ``model`` is the arm the controller knows (its payload included), ``arm_model`` the one simulated
    (default ``model``); ``backend`` (``"auto"``, ``"native"``, ``"xla"``) computes the interrupt machine's
    step and the simulated arm; ``sim_kwargs``: more SimArm arguments (a calibrated twin's).

    Raises:
      FileNotFoundError, TeachFileError: from :func:`gen3jax.control.teach.load_teach` (nothing has moved).
    """
    from gen3jax.control import interrupt, teach, trajectory
    from gen3jax.model import pose
    from gen3jax.robot.sim_arm import SimArm

    traj, arrays, meta = teach.load_teach(path, model)
    lim = trajectory.limits(model)
    traj, used = teach.replay_trajectory(traj, speed, lim)
    config = interrupt.InterruptConfig() if config is None else config
    params = interrupt.interrupt_params(model, config, traj)
    q_start = pose(q0) if isinstance(q0, str) else np.asarray(q0, float)
    offset = trajectory.joint_offset(model, traj.q[0], q_start)
    approach = float(trajectory.move_duration(offset, np.zeros(7), params.limits))
    hand = push_hand(grips, pushes, dtype=model.dtype) if pushes else "none"
    controller = interrupt_controller(model, config, params=params, backend=backend)  # builds meanwhile
    robot = SimArm(model if arm_model is None else arm_model, q0=q_start, hand=hand, seed=seed, backend=backend,
                   **(sim_kwargs or {}))
    result = run_interrupt(robot, model, config, params, approach + float(traj.t[-1]) + tail_s,
                           meta={"file": str(path), "speed": used}, controller=controller)
    report = replay_report(model, params, result, arrays, meta, speed, used)
    return result, report, params


def replay_report(model, params, result, arrays, meta, speed, used) -> dict:
    """The figures of a replay (:func:`gen3jax.runtime.metrics.replay_metrics` and the tracking and
    detection figures of :func:`gen3jax.runtime.metrics.track_metrics`), the speeds and the stop reason."""
    m = metrics.track_metrics(model, params, result.log)
    return {
        **metrics.replay_metrics(model, result.log, arrays, meta, used),
        "speed_requested": speed, "speed_used": used,
        **{k: m[k] for k in ("track_rms_rad", "limit_violations", "detections", "detect_latency_ms",
                             "return_time_s", "finished")},
        "stop_reason": result.stop_reason,
    }
