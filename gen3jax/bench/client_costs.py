"""The client-side cost of each part of a control cycle on a real arm (``gen3jax bench cycle --robot IP``).

:func:`robot_cycle_costs` opens the arm with ``KortexArm(profile=True)``, which times the command checks,
the message changed in place, the RPC and the feedback decode; the controller step is timed on each
sample (its output is not sent: the arm gets zero speed, or its model gravity in torque mode, so nothing
moves). The report gives per-phase median / p99 / max [us], the cycle against its period, and the cyclic
timeout and stale limit the measured round trips call for.
"""

from __future__ import annotations

import math
import time

import numpy as np


def _phase_stats(us) -> dict:
    us = np.asarray(us, float)
    if not len(us):
        return {"median_us": None, "p99_us": None, "max_us": None, "n": 0}
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max()),
            "n": int(len(us))}


def robot_cycle_costs(ip: str, mode: str = "low_level_velocity", n_cycles: int = 2000, *, model=None,
                      arm_factory=None, pace: bool = True) -> dict:
    """Per-phase client-side costs of ``n_cycles`` cycles on the arm at ``ip`` (module docstring).

    ``mode``: the Kortex control path (``"high_level"``, ``"low_level_velocity"`` or ``"low_level_torque"``);
    ``pace``: wait for each period's deadline (1 ms, 25 ms on the high-level path).

    ``arm_factory(model, ip=..., mode=..., profile=True)`` opens the arm (default KortexArm).
    """
    from gen3jax.control.joint import default_gains
    from gen3jax.control.step import ControllerConfig
    from gen3jax.model import gen3
    from gen3jax.robot.kortex import KortexArm, model_gravity
    from gen3jax.runtime.controller import make_controller, normalize_feedback, warm_up
    from gen3jax.types import SafetyError

    model = gen3() if model is None else model
    factory = KortexArm if arm_factory is None else arm_factory
    torque = mode == "low_level_torque"
    period_s = 1e-3 if mode != "high_level" else 0.025
    ctrl = make_controller(model, ControllerConfig(output="torque" if torque else "velocity", dt=period_s))
    gains = default_gains(model)
    warm_up(ctrl, gains, model)
    times = {p: [] for p in ("read", "controller", "command", "cycle")}
    with factory(model, ip=ip, mode=mode, profile=True) as arm:
        arm.set_control_period(period_s)
        start = arm.missed_frames
        for name in arm.cycle_costs.us:
            arm.cycle_costs.us[name].clear()  # the start-up calls are not cycles
        state = ctrl.init(gains, normalize_feedback(arm.read()))
        deadline, stop_reason = time.perf_counter_ns(), None
        try:
            for _ in range(n_cycles):
                if pace:
                    while time.perf_counter_ns() < deadline:
                        pass
                t0 = time.perf_counter_ns()
                fb = normalize_feedback(arm.read())
                t1 = time.perf_counter_ns()
                state, cmd = ctrl.step(gains, state, fb)
                np.asarray(cmd)
                t2 = time.perf_counter_ns()
                if torque:
                    arm.command_torque(model_gravity(model, fb.q))
                else:
                    arm.command_velocity(np.zeros(7))
                t3 = time.perf_counter_ns()
                for name, a, b in (("read", t0, t1), ("controller", t1, t2), ("command", t2, t3), ("cycle", t0, t3)):
                    times[name].append((b - a) * 1e-3)
                deadline += round(period_s * 1e9)
        except SafetyError as err:  # the arm stopped itself (stale feedback...): report what was measured
            stop_reason = str(err)
        missed = arm.missed_frames - start
        costs = {name: list(us) for name, us in arm.cycle_costs.us.items()}  # not the stop's calls
        timeouts, stale_s = arm.timeouts_ms, arm.stale_timeout_s
    phases = {"read": _phase_stats(times["read"]), "controller": _phase_stats(times["controller"]),
              "command": _phase_stats(times["command"])}
    phases.update({f"kortex_{p}": _phase_stats(costs[p]) for p in ("command", "build", "send_receive", "parse")})
    cycle = _phase_stats(times["cycle"])
    rpc = np.asarray(costs["send_receive"], float)
    worst_rpc_ms = float(rpc.max()) * 1e-3 if len(rpc) else math.nan
    return {
        "ip": ip, "mode": mode, "cycles": len(times["cycle"]), "cycles_asked": n_cycles, "stop_reason": stop_reason,
        "period_us": period_s * 1e6, "phases_us": phases,
        "cycle_us": cycle, "over_period": int(np.sum(np.asarray(times["cycle"]) > period_s * 1e6)),
        "missed_frames": int(missed), "timeouts_ms": timeouts, "stale_timeout_ms": stale_s * 1e3,
        # a timeout below the slowest round trip measured drops good answers; a stale limit should
        # hold a few such timeouts in a row before it stops the arm
        "suggested_timeout_ms": math.ceil(1.5 * worst_rpc_ms) if math.isfinite(worst_rpc_ms) else None,
        "suggested_stale_ms": 3 * math.ceil(1.5 * worst_rpc_ms) if math.isfinite(worst_rpc_ms) else None,
    }
