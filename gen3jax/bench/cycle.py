"""``gen3jax bench cycle``: the drag control cycle as the runner calls it, against Pinocchio and the report's method.

One cycle is what :func:`gen3jax.runtime.loop.run_loop` does between ``read()`` and the command:
a feedback sample of NumPy arrays in, the jitted step (:func:`gen3jax.control.admittance.make_step`,
default configuration: diagonal virtual inertia, momentum observer, joint-speed output), the
command back as NumPy. Timed side by side in one run, in interleaved blocks (so that a change of
load on a shared machine hits every path alike), on the same sequence of samples:

- **gen3jax admittance**: the runner's cycle;
- **Pinocchio + NumPy**: the same law written in NumPy (:class:`PinocchioCycle`) on Pinocchio's
  ``crba`` (M, so p = M qd), ``computeCoriolisMatrix`` (C^T qd of the momentum observer) and
  ``computeGeneralizedGravity``, on a Pinocchio model built from ``gen3jax.model.to_urdf``; its
  command is checked against the JAX one (``max_abs_diff``), so like is compared with like;
- **finite differences + NumPy**: the report's method, :func:`gen3jax.verify.reference.fd_control_cycle`
  (M from Jacobians, C qd and G by central differences), then Algorithm 1 in NumPy;
- **gen3jax paper mode**: Algorithm 1 through the same jitted step (the FD path's algorithm in JAX).

- **gen3jax native admittance** / **gen3jax native paper mode**: the same steps compiled to C by
  :mod:`gen3jax.native` (``make_controller(..., backend="auto")``: built, or loaded from the cache),
  where a C compiler builds them; their commands are checked against the XLA step's
  (``native_max_abs_diff_rad_s``); ``native_note`` says why there are no native rows otherwise.

The XLA paths run with ``backend="xla"``. Then a paced 1 kHz loop on the simulated arm (``SimArm``,
hand path ``push_pull_hold_release``) for ``--realtime-s`` seconds, once on XLA (``realtime``: the
jitted step and plant cycle) and once native (``realtime_native``: the native step and plant cycle):
overruns are cycles whose work (control and the 1 ms physics step) ended after the next deadline.
``--realtime-priority N`` runs those loops' thread under ``SCHED_FIFO``
(:class:`gen3jax.runtime.loop.LoopConfig`; what applied is the rows' ``thread_policy``).
Targets are printed beside the figures; the exit status is 0 unless
``--strict`` and a target is missed.

With ``--robot IP`` it measures instead the client-side cost of each part of a cycle on a real arm
(:func:`robot_cycle_costs`): ``KortexArm(profile=True)`` times the command checks, the message
changed in place, the RPC and the feedback decode; the controller step is timed on each sample
(its output is not sent: the arm gets zero speed, or its model gravity in torque mode, so nothing
moves). The report gives per-phase median / p99 / max, the cycle against its period, and the
cyclic timeout and stale limit the measured round trips call for.
"""

from __future__ import annotations

import json
import math
import os
import time

import numpy as np

from gen3jax.runtime.realtime import MAX_REALTIME_PRIORITY

TARGETS = {
    "median_us": 150.0,
    "p99_us": 500.0,
    "fd_over_jax": 200.0,
    "jax_over_pinocchio": 2.0,
    "overrun_pct": 0.1,
    "native_median_us": 10.0,
    "native_overrun_pct": 0.1,
}
CHECK_CYCLES = 400
"""Cycles of the JAX-against-Pinocchio command check (a push on joint 2 from 20 % to 60 % of them)."""


# --- the admittance law in NumPy (mirrors gen3jax.control.admittance, written again) ----------


def _deadband(x, d, w):
    def g(y):
        return (np.clip(y, -w, w) + w) ** 2 / (4.0 * w) + np.maximum(y - w, 0.0)

    return g(x - d) - g(-x - d)


def _soft_clip(x, limit, knee=0.8):
    c, b = (1.0 - knee) * limit, knee * limit

    def phi(e):
        return e - c * np.tanh(e / c)

    return x - phi(np.maximum(x - b, 0.0)) + phi(np.maximum(-x - b, 0.0))


class PinocchioCycle:
    """The default admittance cycle on Pinocchio dynamics and NumPy arithmetic.

    Args:
      model: the gen3jax model (exported with ``to_urdf``; gravity set from ``model.W_g``).
      gains: :class:`gen3jax.control.gains.AdmittanceGains`.
      dt: control period [s].
    """

    def __init__(self, model, gains, dt: float = 1e-3):
        import pinocchio as pin

        from gen3jax.control.gains import LIMITED_JOINTS
        from gen3jax.model import to_urdf

        self.pin = pin
        self.m = pin.buildModelFromXML(to_urdf(model))
        self.m.gravity.linear = np.asarray(model.W_g, dtype=float)
        self.d = self.m.createData()
        self.dt = dt
        # continuous joints have (cos, sin) in Pinocchio's configuration vector
        self._idx = [(self.m.joints[j].idx_q, self.m.joints[j].nq) for j in range(1, self.m.njoints)]
        g = {k: np.asarray(v, dtype=float) for k, v in gains._asdict().items()}
        self.g = g
        self.lim = np.array(LIMITED_JOINTS)
        self.q_lo = np.asarray(model.q_lower, float)[self.lim]
        self.q_up = np.asarray(model.q_upper, float)[self.lim]
        self.continuous = np.isinf(np.asarray(model.q_upper, float))
        self.v_max = g["speed_fraction"] * np.asarray(model.qd_max, float)
        self.a_obs = np.exp(-g["observer_gain"] * dt)
        self.alpha = 1.0 - np.exp(-2.0 * np.pi * g["cutoff_hz"] * dt)
        self.denominator = g["inertia"] + dt * g["damping"] + dt * dt * g["stiffness"]
        self._qp = np.zeros(self.m.nq)

    def q_pin(self, q) -> np.ndarray:
        qp = self._qp
        for (i, n), x in zip(self._idx, q, strict=True):
            if n == 2:
                qp[i], qp[i + 1] = math.cos(x), math.sin(x)
            else:
                qp[i] = x
        return qp

    def terms(self, q, qd):
        """(p = M qd, dL/dq = C^T qd - G, C qd + G) from Pinocchio."""
        pin, m, d = self.pin, self.m, self.d
        qp = self.q_pin(q)
        M = pin.crba(m, d, qp)
        M = np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle
        C = pin.computeCoriolisMatrix(m, d, qp, qd)
        G = pin.computeGeneralizedGravity(m, d, qp)
        return M @ qd, C.T @ qd - G, C @ qd + G

    def init(self, fb) -> None:
        """The state at the first sample (as :func:`gen3jax.control.admittance.init_state`)."""
        q, qd, tau = (np.asarray(x, float) for x in (fb.q, fb.qd, fb.tau))
        p, dL, bias = self.terms(q, qd)
        self.p, self.u, self.r = p, tau + dL, bias - tau
        self.tau_f = np.zeros(7)
        self.v = np.zeros(7)
        self.q_anchor = q.copy()

    def __call__(self, fb) -> np.ndarray:
        """One cycle: feedback in, joint-speed command [rad/s] out."""
        g, dt = self.g, self.dt
        q, qd, tau = (np.asarray(x, float) for x in (fb.q, fb.qd, fb.tau))
        if fb.fault & ~8 or not (np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(tau).all()):
            self.v = np.zeros(7)
            return self.v
        p, dL, _ = self.terms(q, qd)
        u = tau + dL
        self.r = self.a_obs * self.r + (1.0 - self.a_obs) * ((p - self.p) / dt - 0.5 * (u + self.u))
        self.p, self.u = p, u
        self.tau_f = self.tau_f + self.alpha * (_deadband(self.r, g["deadband"], g["deadband_width"]) - self.tau_f)
        ql = q[self.lim]
        d_lo, d_up = ql - self.q_lo, self.q_up - ql
        zone = g["repulsion_zone"]
        dq = q - self.q_anchor
        dq = np.where(self.continuous, np.arctan2(np.sin(dq), np.cos(dq)), dq)
        force = self.tau_f - g["stiffness"] * dq
        v0 = self.v
        v_free = (g["inertia"] * v0 + dt * force) / self.denominator
        # the limit repulsion only brakes motion into a limit, and at most to zero speed
        repulsion = np.zeros(7)
        repulsion[self.lim] = g["repulsion_gain"] * (np.maximum(zone - d_lo, 0.0) - np.maximum(zone - d_up, 0.0))
        into = repulsion * v_free < 0.0
        v_braked = v_free + dt * np.where(into, repulsion, 0.0) / self.denominator
        v_star = np.where(into, np.where(v_free < 0.0, np.minimum(v_braked, 0.0), np.maximum(v_braked, 0.0)),
                          v_braked)
        s_lo, s_up = np.ones(7), np.ones(7)
        s_lo[self.lim], s_up[self.lim] = _smoothstep(d_lo / zone), _smoothstep(d_up / zone)
        v = np.clip(v0 + dt * _soft_clip((v_star - v0) / dt, g["accel_max"]), -self.v_max * s_lo, self.v_max * s_up)
        self.v = v
        return v


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


class FDPaperCycle:
    """The report's cycle: finite-difference dynamics (:mod:`gen3jax.verify.reference`) and Algorithm 1."""

    def __init__(self, model, gains, dt: float = 1e-3):
        from gen3jax.verify import reference

        self.ref, self.model, self.dt = reference, model, dt
        self.body = reference.bodies(model)
        self.k = float(np.asarray(gains.k))
        self.threshold = np.asarray(gains.threshold, float)

    def __call__(self, fb) -> np.ndarray:
        q, qd, tau = (np.asarray(x, float) for x in (fb.q, fb.qd, fb.tau))
        tau_th = np.where(np.abs(tau) < self.threshold, 0.0, tau)
        cyc = self.ref.fd_control_cycle(self.model, q, qd, tau_th, body=self.body)
        qdd = -cyc.qdd  # M^-1 (G + C qd - tau_th): the hand torque's acceleration, joint-axis signs
        qd_d = qd + qdd * self.dt
        q_d = q + qd_d * self.dt + 0.5 * qdd * self.dt**2
        return -self.k * (q - q_d)


def feedback_samples(model, n: int, seed: int = 0, dt: float = 1e-3):
    """n feedback samples of a slow motion near "home": q, qd consistent, tau = G(q) + 0.2 N m noise."""
    import jax

    from gen3jax import dynamics
    from gen3jax.model import pose
    from gen3jax.types import Feedback

    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    w = 2 * np.pi * rng.uniform(0.2, 0.6, 7)
    a = rng.uniform(0.05, 0.15, 7)
    q = pose("home") + a * np.sin(np.outer(t, w))
    qd = a * w * np.cos(np.outer(t, w))
    G = np.asarray(jax.jit(jax.vmap(lambda x: dynamics.gravity(model, x)))(q))
    tau = G + 0.2 * rng.standard_normal((n, 7))
    tau[:, 1] += np.where((t > 0.2 * t[-1]) & (t < 0.6 * t[-1]), 6.0, 0.0)  # a push on joint 2
    return [Feedback(float(t[i]), q[i], qd[i], tau[i], 0) for i in range(n)]


def _stats(us) -> dict:
    us = np.asarray(us, float)
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "min_us": float(us.min()),
        "n": int(len(us)),
    }


def collect(
    n_cycles: int = 5000, fd_cycles: int = 1000, realtime_s: float = 5.0, seed: int = 0, paper: bool = True,
    loop_kwargs: dict | None = None,
) -> dict:
    """Time every path (module docstring); returns the report dict. ``loop_kwargs``: more
    :class:`gen3jax.runtime.loop.LoopConfig` fields of the paced loops (``realtime_priority``)."""
    import jax

    from gen3jax.control.admittance import ControllerConfig
    from gen3jax.control.gains import default_gains, default_paper_gains
    from gen3jax.model import gen3
    from gen3jax.runtime.controller import make_controller, normalize_feedback

    model = gen3()
    gains, pgains = default_gains(model), default_paper_gains(model)
    samples = feedback_samples(model, n_cycles, seed)

    paths = {}
    ctrl = make_controller(model, ControllerConfig(), "xla")
    jstate = [ctrl.init(gains, normalize_feedback(samples[0]))]

    def jax_cycle(fb):
        jstate[0], cmd = ctrl.step(gains, jstate[0], normalize_feedback(fb))
        return np.asarray(cmd)

    paths["gen3jax admittance"] = jax_cycle
    # the native step (gen3jax.native, built or loaded from the cache), where a C compiler builds it
    native_ctrl = make_controller(model, ControllerConfig(), "auto")
    native_paths = {"gen3jax native admittance": (native_ctrl, gains)}
    if paper:
        native_paths["gen3jax native paper mode"] = (make_controller(model, ControllerConfig(mode="paper"), "auto"),
                                                     pgains)
    native_note = next((c.note for c, _ in native_paths.values() if c.backend != "native"), None)
    for name, (c, g) in native_paths.items():
        if c.backend == "native":
            paths[name] = _cycle_of(c, g, samples[0])
    has_pin = True
    try:
        pin_cycle = PinocchioCycle(model, gains)
        pin_cycle.init(samples[0])
        paths["pinocchio + numpy"] = pin_cycle
    except ImportError:
        has_pin = False
    paths["finite differences + numpy"] = FDPaperCycle(model, pgains)
    if paper:
        pctrl = make_controller(model, ControllerConfig(mode="paper"), "xla")
        pstate = [pctrl.init(pgains, normalize_feedback(samples[0]))]

        def paper_cycle(fb):
            pstate[0], cmd = pctrl.step(pgains, pstate[0], normalize_feedback(fb))
            return np.asarray(cmd)

        paths["gen3jax paper mode"] = paper_cycle

    # warm-up (compilation) and the cross-check: JAX and Pinocchio on 400 samples with a push
    jax.block_until_ready(jax_cycle(samples[0]))
    diff = cmd_scale = None
    if has_pin:
        check = feedback_samples(model, CHECK_CYCLES, seed + 1)
        jstate[0] = ctrl.init(gains, normalize_feedback(check[0]))
        pin_cycle.init(check[0])
        pairs = [(jax_cycle(fb), pin_cycle(fb)) for fb in check[1:]]
        diff = max(float(np.abs(a - b).max()) for a, b in pairs)
        cmd_scale = max(float(np.abs(b).max()) for _, b in pairs)
        jstate[0] = ctrl.init(gains, normalize_feedback(samples[0]))
        pin_cycle.init(samples[0])
    native_diff = None
    if "gen3jax native admittance" in paths:  # the native step against the XLA one, same samples
        check = feedback_samples(model, CHECK_CYCLES, seed + 2)
        xla_check, native_check = _cycle_of(ctrl, gains, check[0]), _cycle_of(native_ctrl, gains, check[0])
        native_diff = max(float(np.abs(xla_check(fb) - native_check(fb)).max()) for fb in check[1:])
    for fn in paths.values():
        fn(samples[1])

    times = {name: [] for name in paths}
    block = 250
    for start in range(0, n_cycles, block):
        for name, fn in paths.items():
            stop = start + (max(1, block * fd_cycles // n_cycles) if name.startswith("finite") else block)
            for fb in samples[start : min(stop, n_cycles)]:
                t0 = time.perf_counter_ns()
                fn(fb)
                times[name].append(time.perf_counter_ns() - t0)
    latency = {name: _stats(np.asarray(v) * 1e-3) for name, v in times.items()}
    jax_med = latency["gen3jax admittance"]["median_us"]
    report = {
        "cycles": n_cycles,
        "cpu_count": os.cpu_count(),
        "latency_us": latency,
        "pinocchio_max_abs_diff_rad_s": diff,
        "pinocchio_command_scale_rad_s": cmd_scale if has_pin else None,
        "fd_over_jax": latency["finite differences + numpy"]["median_us"] / jax_med,
        "jax_over_pinocchio": jax_med / latency["pinocchio + numpy"]["median_us"] if has_pin else None,
        "native_note": native_note,
        "native_max_abs_diff_rad_s": native_diff,
        "native_over_pinocchio": (latency["gen3jax native admittance"]["median_us"]
                                  / latency["pinocchio + numpy"]["median_us"]
                                  if has_pin and "gen3jax native admittance" in latency else None),
    }
    # the native loop first: nothing of the XLA loop's run (its worker threads, its garbage) runs beside it
    loop_kwargs = loop_kwargs or {}
    report["realtime_native"] = realtime_run(model, gains, realtime_s, "auto", **loop_kwargs) if realtime_s > 0 \
        else None
    report["realtime"] = realtime_run(model, gains, realtime_s, "xla", **loop_kwargs) if realtime_s > 0 else None
    report["targets"] = _targets(report)
    return report


def _cycle_of(controller, gains, first):
    """``fb -> command`` (NumPy) of a controller from :func:`gen3jax.runtime.controller.make_controller`."""
    from gen3jax.runtime.controller import normalize_feedback

    state = [controller.init(gains, normalize_feedback(first))]
    step = controller.step

    def cycle(fb):
        state[0], cmd = step(gains, state[0], normalize_feedback(fb))
        return np.asarray(cmd)

    return cycle


def realtime_run(model, gains, seconds: float, backend: str = "auto", **loop_kwargs) -> dict:
    """A paced 1 kHz drag on the simulated arm, controller and plant cycle on ``backend``; overruns and
    cycle statistics (``backend``: what ran, ``"native"`` or ``"xla"``; ``thread_policy``: the loop
    thread's, from ``loop_kwargs``, more :class:`gen3jax.runtime.loop.LoopConfig` fields)."""
    from gen3jax.control.admittance import ControllerConfig
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.runtime.controller import make_controller
    from gen3jax.runtime.loop import LoopConfig, run_loop

    ctrl = make_controller(model, ControllerConfig(), backend)  # built while the arm is made
    arm = SimArm(model, hand="push_pull_hold_release", realtime=True, backend=backend)
    res = run_loop(
        arm, ctrl, gains, LoopConfig(rate_hz=1000.0, duration_s=seconds, realtime=True, max_cycle_periods=1e6,
                                     **loop_kwargs)
    )  # measure, do not stop
    a = res.log.arrays
    return {
        "seconds": seconds,
        "cycles": res.stats.n_cycles,
        "overruns": res.stats.overruns,
        "overrun_pct": res.stats.overrun_pct,
        "cycle_median_us": res.stats.median_us,
        "cycle_p99_us": res.stats.p99_us,
        "busy_median_us": float(np.median(a["busy_us"])),
        "busy_p99_us": float(np.percentile(a["busy_us"], 99)),
        "late_p99_us": float(np.percentile(a["late_us"], 99)),
        "stop_reason": res.stop_reason,
        "backend": ctrl.backend,
        "plant_backend": arm.backend,
        "thread_policy": res.log.meta.get("thread_policy"),
        "thread_policy_note": res.log.meta.get("thread_policy_note"),
    }


def _targets(r: dict) -> list[dict]:
    j = r["latency_us"]["gen3jax admittance"]
    rows = [
        ("cycle median [us]", j["median_us"], "<=", TARGETS["median_us"]),
        ("cycle p99 [us]", j["p99_us"], "<=", TARGETS["p99_us"]),
        ("finite differences / gen3jax", r["fd_over_jax"], ">=", TARGETS["fd_over_jax"]),
        ("gen3jax / Pinocchio (aim)", r["jax_over_pinocchio"], "<=", TARGETS["jax_over_pinocchio"]),
        ("overruns at 1 kHz [%]", r["realtime"]["overrun_pct"] if r["realtime"] else None, "<", TARGETS["overrun_pct"]),
    ]
    native = r["latency_us"].get("gen3jax native admittance")
    rt = r.get("realtime_native")
    rt_native = rt if rt and rt["backend"] == "native" and rt["plant_backend"] == "native" else None
    rows += [
        ("native step median [us]", native["median_us"] if native else None, "<=", TARGETS["native_median_us"]),
        ("native / Pinocchio (aim)", r.get("native_over_pinocchio"), "<=", TARGETS["jax_over_pinocchio"]),
        ("overruns at 1 kHz, native [%]", rt_native["overrun_pct"] if rt_native else None, "<",
         TARGETS["native_overrun_pct"]),
    ]
    out = []
    for name, value, op, target in rows:
        passed = (
            None
            if value is None
            else bool(value <= target if op == "<=" else value >= target if op == ">=" else value < target)
        )
        out.append({"name": name, "value": value, "op": op, "target": target, "passed": passed})
    return out


def format_report(r: dict) -> str:
    """The report as plain text."""
    from gen3jax.bench.timing import target_table

    out = [
        f"gen3jax bench cycle: {r['cycles']} cycles, NumPy feedback in, NumPy command out, "
        f"{r['cpu_count']} CPU cores (interleaved blocks)",
        "",
        f"  {'path':<30} {'median us':>10} {'p99 us':>10} {'min us':>9} {'cycles':>7} {'/ gen3jax':>10}",
    ]
    jax_med = r["latency_us"]["gen3jax admittance"]["median_us"]
    for name, v in r["latency_us"].items():
        out.append(
            f"  {name:<30} {v['median_us']:10.1f} {v['p99_us']:10.1f} {v['min_us']:9.1f} {v['n']:7d} "
            f"{v['median_us'] / jax_med:9.2f}x"
        )
    if r["pinocchio_max_abs_diff_rad_s"] is not None:
        out.append(
            f"  same law check: |command(gen3jax) - command(pinocchio)| <= "
            f"{r['pinocchio_max_abs_diff_rad_s']:.2e} rad/s over {CHECK_CYCLES - 1} cycles "
            f"(commands up to {r['pinocchio_command_scale_rad_s']:.2f} rad/s)"
        )
    if r.get("native_max_abs_diff_rad_s") is not None:
        out.append(f"  native check: |command(native) - command(XLA)| <= {r['native_max_abs_diff_rad_s']:.2e} rad/s "
                   f"over {CHECK_CYCLES - 1} cycles")
    if r.get("native_note"):
        out.append(f"  no native rows: {r['native_note']}")
    for key in ("realtime", "realtime_native"):
        rt = r.get(key)
        if not rt:
            continue
        out += [
            "",
            f"  paced 1 kHz drag on SimArm for {rt['seconds']:g} s (controller {rt['backend']}, plant "
            f"{rt['plant_backend']}): {rt['overruns']} overruns in {rt['cycles']} cycles ({rt['overrun_pct']:.2f} %)",
            f"    control cycle median {rt['cycle_median_us']:.0f} us, p99 {rt['cycle_p99_us']:.0f} us; "
            f"with the physics step median {rt['busy_median_us']:.0f} us, p99 {rt['busy_p99_us']:.0f} us; "
            f"wake-up late p99 {rt['late_p99_us']:.0f} us"
            + (f"; loop thread {rt['thread_policy']}" if rt.get("thread_policy") else "")
            + (f" ({rt['thread_policy_note']})" if rt.get("thread_policy_note") else ""),
        ]
    out += ["", *target_table(r["targets"], 32)]
    return "\n".join(out)


def _phase_stats(us) -> dict:
    us = np.asarray(us, float)
    if not len(us):
        return {"median_us": None, "p99_us": None, "max_us": None, "n": 0}
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max()),
            "n": int(len(us))}


def robot_cycle_costs(ip: str, mode: str = "low_level_velocity", n_cycles: int = 2000, *, model=None,
                      arm_factory=None, pace: bool = True) -> dict:
    """Per-phase client-side costs of ``n_cycles`` cycles on the arm at ``ip`` (module docstring).

    ``arm_factory(model, ip=..., mode=..., profile=True)`` opens the arm (default KortexArm).
    """
    from gen3jax.control.admittance import ControllerConfig
    from gen3jax.control.gains import default_gains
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


def format_robot_report(r: dict) -> str:
    """The per-phase costs as plain text."""
    out = [f"gen3jax bench cycle --robot {r['ip']}: {r['mode']}, {r['cycles']} cycles, period {r['period_us']:.0f} us",
           "", f"  {'phase (client side)':<24} {'median us':>10} {'p99 us':>10} {'max us':>10} {'calls':>7}"]
    for name, v in {**r["phases_us"], "whole cycle": r["cycle_us"]}.items():
        if v["n"]:
            out.append(f"  {name:<24} {v['median_us']:10.1f} {v['p99_us']:10.1f} {v['max_us']:10.1f} {v['n']:7d}")
    if r["stop_reason"]:
        out += ["", f"  the arm stopped after {r['cycles']} cycles: {r['stop_reason']}"]
    out += ["", f"  cycles over the period: {r['over_period']}; missed frames: {r['missed_frames']}",
            f"  timeouts now: {r['timeouts_ms']}; stale limit {r['stale_timeout_ms']:.0f} ms",
            f"  from these round trips: timeout >= {r['suggested_timeout_ms']} ms, "
            f"stale limit >= {r['suggested_stale_ms']} ms"]
    return "\n".join(out)


def _int_in(lo: int, hi: int):
    """An argparse ``type``: an integer in [lo, hi]."""
    import argparse

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi}], got {text!r}")
        return value

    parse.__name__ = "integer"
    return parse


def add_arguments(parser) -> None:
    """The options of ``gen3jax bench cycle``."""
    parser.add_argument("--cycles", type=int, default=5000,
                        help="timed cycles per path, or on the arm with --robot (default 5000)")
    parser.add_argument(
        "--fd-cycles", type=int, default=1000, help="timed cycles of the (slow) finite-difference path (default 1000)"
    )
    parser.add_argument(
        "--realtime-s",
        type=float,
        default=5.0,
        help="seconds of the paced 1 kHz loop on the simulated arm (0: skip; default 5)",
    )
    parser.add_argument("--realtime-priority", type=_int_in(1, MAX_REALTIME_PRIORITY), metavar="N",
                        help="the paced loops' thread under SCHED_FIFO at priority N in [1, 98], the watchdog one "
                             "above (default: off)")
    parser.add_argument("--no-paper", action="store_true", help="skip the JAX paper-mode path")
    parser.add_argument("--seed", type=int, default=0, help="seed of the feedback samples")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    parser.add_argument("--strict", action="store_true", help="exit 1 when a target is missed")
    parser.add_argument("--robot", metavar="IP", help="measure the per-cycle client-side costs on this real arm "
                        "(nothing moves: zero speed, or gravity hold in torque mode)")
    parser.add_argument("--kortex-mode", choices=("high_level", "low_level_velocity", "low_level_torque"),
                        default="low_level_velocity",
                        help="with --robot: the control path (default low_level_velocity)")


def run(args) -> int:
    """Run ``gen3jax bench cycle``; 0 unless ``--strict`` and a target is missed."""
    import gen3jax
    from gen3jax.files import json_safe
    from gen3jax.runtime.cache import enable_compilation_cache

    enable_compilation_cache()
    gen3jax.enable_float64()
    if getattr(args, "robot", None):
        report = robot_cycle_costs(args.robot, args.kortex_mode, args.cycles)
        print(json.dumps(json_safe(report), allow_nan=False) if args.json else format_robot_report(report))
        return 1 if report["stop_reason"] else 0
    report = collect(args.cycles, args.fd_cycles, args.realtime_s, args.seed, paper=not args.no_paper,
                     loop_kwargs={"realtime_priority": args.realtime_priority})
    print(json.dumps(json_safe(report), allow_nan=False) if args.json else format_report(report))
    missed = any(t["passed"] is False for t in report["targets"])
    return 1 if (args.strict and missed) else 0
