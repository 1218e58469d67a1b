r"""The closed loop without contacts on gen3jax's own dynamics: the MJX rollout with ``mjx.step`` replaced.

The MJX plant of :func:`gen3jax.sim.mjx_rollout.make_plant` (``limits=False``) is the arm with rotor
inertia ``a``, viscous joint damping ``d`` (0 unless a calibration sets it), no constraints and MuJoCo's Euler
integrator (the damping implicit). Here the same period is

.. math::

    \ddot q = (M(q) + \mathrm{diag}(a + h d))^{-1} (\tau - C(q, \dot q)\dot q - G(q) - d \dot q), \quad
    \dot q' = \dot q + h \ddot q, \quad q' = q + h \dot q'

(:func:`gen3jax.sim.mjx_rollout.euler_step`: :func:`gen3jax.dynamics.mass_matrix_and_bias`, its Cholesky solves;
semi-implicit Euler as MuJoCo's; the MJX rollout runs the same step on a plant of ``physics="fused"``),
in :func:`gen3jax.sim.mjx_rollout.physics_step` itself on that plant, with all it does (a calibrated plant's
feedback latency on every scenario's delay, :func:`gen3jax.sim.mjx_rollout.with_plant_latency`): the push,
the plant cycle :func:`gen3jax.sim.plant.sim_cycle` (servo, sensors, delay line, hand) and, every ``divisor``
periods, :func:`gen3jax.control.step.controller_step` (through the MJX rollout's own
``control_period`` helpers). So it follows the plant, the servo and the laws as they change.

Three forms of one rollout (``engine``):

- ``"xla"``: the MJX rollout itself on the plant with ``physics="fused"`` (:func:`fused`): ``vmap`` over scenarios
  of a ``lax.scan`` over control periods; reverse- and forward-mode differentiable, records every period;
- ``"lanes"``: one control period of one scenario traced by :mod:`gen3jax.native` into its scalar
  graph (constants folded, common subexpressions shared) and run as a batch of scalars
  (:mod:`gen3jax.native.lanes`): every scalar operation one elementwise operation on a (B,)
  vector, inside a ``lax.fori_loop`` over control periods, so XLA fuses a period into a few
  kernels, one thread per scenario, state in registers; final state only. Sensor noise is drawn
  in plain JAX per period (the same keys as the MJX rollout) and enters the graph as an input;
- ``"kernel"``: the same scalar graph and the whole time loop in one kernel (:mod:`gen3jax.native.cuda`: CUDA
  through ``jax.ffi`` on a GPU, the same source as host C++ on a CPU), one thread per scenario (with forward
  sensitivities: per scenario and tangent, the period's ``jax.jvp`` in the same graph), the state in the
  thread's locals, the noise of every period drawn by XLA beforehand (:func:`noise_stream`) and read per period;
  final state only. Where it cannot be built (no nvcc), a :class:`KernelFallback` warning and the ``"xla"`` form.

Example::

    plant = mjx_rollout.make_plant(model)
    cfg = mjx_rollout.RolloutConfig(n_steps=1000, record=False)
    final = simulate(plant, cfg, gains, scn, engine="kernel")[0].qpos   # (B, 7)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.flatten_util
import jax.numpy as jnp

from gen3jax.sim import mjx_rollout
from gen3jax.sim.mjx_rollout import Carry, Plant, RolloutConfig
from gen3jax.sim.scenarios import Scenarios
from gen3jax.types import N_JOINTS, Gen3jaxError

ENGINES = ("xla", "lanes", "kernel")


class FusedRolloutError(Gen3jaxError, ValueError):
    """A fused rollout asked for what it does not do (an unknown engine, records from lanes or the kernel)."""


class KernelFallback(UserWarning):
    """Issued when the ``"kernel"`` engine cannot be built here and the ``"xla"`` form runs instead (the message
    is the one-line reason)."""


def control_period(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios, carry: Carry, k0, noise=None):
    """The controller on the delivered sample, then ``divisor`` physics periods from index ``k0``:
    ``(carry, records with leading axis divisor or None)``. ``noise``: (divisor, 14) or None (drawn here)."""
    ctrl, cmd = mjx_rollout.controller_step(plant.model, cfg.controller, gains, carry.ctrl,
                                            mjx_rollout.delivered(plant.model, carry.out))
    held, torque_mode = mjx_rollout.held_command(cfg, plant.model, cmd, carry.qpos)
    carry = carry._replace(ctrl=ctrl, cmd=held, torque_mode=torque_mode)
    recs, plant = [], fused(plant)
    for j in range(cfg.divisor):  # unrolled: one straight-line period for the lanes form
        carry, rec = mjx_rollout.physics_step(plant, cfg, scn, carry, k0 + j, None if noise is None else noise[j])
        recs.append(rec)
    return carry, (jax.tree.map(lambda *r: jnp.stack(r), *recs) if cfg.record else None)


def fused(plant: Plant) -> Plant:
    """The plant with ``physics="fused"``: what the MJX rollout runs with :func:`gen3jax.sim.mjx_rollout.euler_step`
    for ``mjx.step`` (the ``"xla"`` form)."""
    return plant if plant.physics == "fused" else dataclasses.replace(plant, physics="fused")


def rollout(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios):
    """One scenario (no batch axis) in the ``"xla"`` form: ``(final Carry, Record with leading axis n_steps or
    None)``: :func:`gen3jax.sim.mjx_rollout.rollout` on :func:`fused` ``(plant)`` (full BPTT)."""
    return mjx_rollout.rollout(fused(plant), cfg, gains, scn)


def rollout_batch(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios, gains_batched: bool = False):
    """:func:`rollout` vmapped over the scenarios' leading axis (and the gains' if ``gains_batched``)."""
    return mjx_rollout.rollout_batch(fused(plant), cfg, gains, scn, gains_batched)


_PROGRAMS: dict = {}


def plant_key(plant: Plant) -> str:
    """A key of the plant's value (its tree structure, static fields and every leaf's dtype, shape and bytes): the
    traces below fold the plant's numbers in as constants, so they are cached by value, never by object id."""
    import hashlib

    import numpy as np

    leaves, tree = jax.tree.flatten(plant)
    h = hashlib.sha256(str(tree).encode())
    for x in leaves:
        a = np.asarray(x)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _structure_key(tree) -> tuple:
    structure = jax.tree.map(lambda x: (jnp.shape(x), jnp.result_type(x).name), tree)
    return str(jax.tree.structure(structure)), tuple(jax.tree.leaves(structure))


def _one_record(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios) -> tuple:
    """``(gains, scenario, Carry)`` of zeros in the shapes and dtypes of one record (no batch axis): what a
    period is traced on, so one trace serves every value the caller runs."""
    def zeros(x):
        return jnp.zeros(jnp.shape(x), jnp.result_type(x))

    gains = jax.tree.map(zeros, gains)
    scn1 = jax.tree.map(lambda x: zeros(x)[0], scn)
    shapes = jax.eval_shape(lambda s: mjx_rollout.init_carry(plant, cfg, gains, s), scn1)
    return gains, scn1, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def lanes_program(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios):
    """The :class:`gen3jax.native.lanes.Program` of one control period of one scenario: inputs (gains, scenario,
    Carry, k0, noise (divisor, 14)), output the Carry. Traced once per plant value (:func:`plant_key`), config
    and argument structure (shapes and dtypes) in a process; call it outside ``jax.jit`` (the plant's numbers
    become the graph's constants), as :func:`simulate` and :func:`final_sensitivities` do."""
    from gen3jax.native import lanes

    if cfg.record:
        raise FusedRolloutError("fused rollout: the lanes engine returns the final state only (record=False)")
    cfg, scn = mjx_rollout.with_plant_latency(plant, cfg, scn)
    gains, scn1, carry1 = _one_record(plant, cfg, gains, scn)
    key = (plant_key(plant), cfg, _structure_key((gains, scn1, carry1)))
    entry = _PROGRAMS.get(key)
    if entry is None:
        def period(gains, scn, carry, k0, noise):
            return control_period(plant, cfg, gains, scn, carry, k0, noise)[0]

        noise = jnp.zeros((cfg.divisor, 2 * N_JOINTS), plant.model.dtype)
        entry = _PROGRAMS[key] = lanes.program(period, gains, scn1, carry1, jnp.int32(0), noise)
    return entry


def rollout_lanes(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios, program=None) -> Carry:
    """The ``"lanes"`` form over the batch (leading axis B of ``scn``; gains shared): the final Carry."""
    prog = lanes_program(plant, cfg, gains, scn) if program is None else program
    cfg, scn = mjx_rollout.with_plant_latency(plant, cfg, scn)  # as lanes_program did
    dtype = plant.model.dtype
    batch = scn.n
    carry0 = jax.vmap(lambda s: mjx_rollout.init_carry(plant, cfg, gains, s))(scn)
    g_b = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), gains)
    n_fixed = len(jax.tree.leaves((g_b, scn)))
    fixed = prog.split((g_b, scn))
    n_carry = len(jax.tree.leaves(carry0))

    def body(i, xs):
        k0 = jnp.asarray(i * cfg.divisor, jnp.int32)
        ks = k0 + jnp.arange(cfg.divisor, dtype=jnp.int32)
        noise = jax.vmap(lambda s: jax.vmap(lambda k: mjx_rollout._noise(cfg, s, k + 1, dtype))(ks))(scn)
        extra = prog.split((jnp.broadcast_to(k0, (batch,)), noise), first=n_fixed + n_carry)
        return tuple(prog.flat(fixed + list(xs) + extra))

    xs0 = tuple(prog.split(carry0, first=n_fixed))
    return prog.join(list(jax.lax.fori_loop(0, cfg.n_steps // cfg.divisor, body, xs0)))


def _is_float(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.floating)


def _kernel_period(plant: Plant, cfg: RolloutConfig, tangents: bool):
    """The period the kernel loops: ``(gains, scn, carry, k0, noise) -> carry``, or with ``tangents``
    ``(gains, scn, dgains, carry, dcarry, k0, noise) -> (carry, dcarry)``: ``jax.jvp`` of the same period along one
    tangent of the gains' and the carry's float leaves (``dgains``, ``dcarry``: lists of those leaves' tangents)."""
    def period(gains, scn, carry, k0, noise):
        return control_period(plant, cfg, gains, scn, carry, k0, noise)[0]

    if not tangents:
        return period

    def period_jvp(gains, scn, dgains, carry, dcarry, k0, noise):
        g_leaves, g_tree = jax.tree.flatten(gains)
        c_leaves, c_tree = jax.tree.flatten(carry)
        gi = [i for i, x in enumerate(g_leaves) if _is_float(x)]
        ci = [i for i, x in enumerate(c_leaves) if _is_float(x)]

        def f(g_float, c_float):
            g, c = list(g_leaves), list(c_leaves)
            for i, v in zip(gi, g_float, strict=True):
                g[i] = v
            for i, v in zip(ci, c_float, strict=True):
                c[i] = v
            out = period(jax.tree.unflatten(g_tree, g), scn, jax.tree.unflatten(c_tree, c), k0, noise)
            leaves = jax.tree.leaves(out)
            return [leaves[i] for i in ci], out

        _, dout, out = jax.jvp(f, ([g_leaves[i] for i in gi], [c_leaves[i] for i in ci]), (list(dgains), list(dcarry)),
                               has_aux=True)
        return out, dout

    return period_jvp


_KERNEL_TRACES: dict = {}


def kernel_trace(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios, tangents: bool = False) -> tuple:
    """``(traced, loop)`` of the closed loop for :func:`gen3jax.native.cuda.kernel`: the period of
    :func:`_kernel_period` as a scalar graph, the Carry (and its tangents) fed back, the counter k0 = p * divisor,
    the sensor noise streamed per period. Traced once per plant value, config and argument structure in a
    process; call outside ``jax.jit``."""
    from gen3jax.native import cuda
    from gen3jax.native.api import trace_graph

    if cfg.record:
        raise FusedRolloutError("fused rollout: the kernel engine returns the final state only (record=False)")
    cfg, scn = mjx_rollout.with_plant_latency(plant, cfg, scn)
    # a period does not depend on the horizon, the chunks or remat: one kernel serves every horizon
    cfg = dataclasses.replace(cfg, n_steps=cfg.divisor, chunk=None, remat=False)

    gains, scn1, carry1 = _one_record(plant, cfg, gains, scn)
    key = (plant_key(plant), cfg, tangents, _structure_key((gains, scn1, carry1)))
    entry = _KERNEL_TRACES.get(key)
    if entry is None:
        noise = jnp.zeros((cfg.divisor, 2 * N_JOINTS), plant.model.dtype)
        n_g, n_s, n_c = (len(jax.tree.leaves(x)) for x in (gains, scn1, carry1))
        if tangents:
            dg = [x for x in jax.tree.leaves(gains) if _is_float(x)]
            dc = [x for x in jax.tree.leaves(carry1) if _is_float(x)]
            args = (gains, scn1, dg, carry1, dc, jnp.int32(0), noise)
            first, n_state = n_g + n_s + len(dg), n_c + len(dc)
        else:
            args = (gains, scn1, carry1, jnp.int32(0), noise)
            first, n_state = n_g + n_s, n_c
        traced = trace_graph(_kernel_period(plant, cfg, tangents), *args)
        loop = cuda.Loop(feedback=tuple((j, first + j) for j in range(n_state)), counter=first + n_state,
                         counter_step=cfg.divisor, stream=first + n_state + 1)
        entry = _KERNEL_TRACES[key] = (traced, loop)
    return entry


def kernel_program(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios, tangents: bool = False):
    """The :class:`gen3jax.native.cuda.Kernel` of :func:`kernel_trace`: one thread a scenario (with ``tangents``:
    a scenario and one tangent), the control periods a loop inside, final state only; built for the default
    device's platform (nvcc on a GPU, host C++ on a CPU) or found in the cache. Raises
    :class:`gen3jax.native.cuda.KernelUnavailable` (one line) where it cannot be built."""
    from gen3jax.native import cuda

    return cuda.kernel(*kernel_trace(plant, cfg, gains, scn, tangents))


def noise_stream(cfg: RolloutConfig, scn: Scenarios, dtype):
    """The sensor normals of every physics period, as the kernel reads them: (n_periods, B, divisor * 14), period p
    of scenario b holding those of physics indices p * divisor + j + 1 (the MJX rollout's keys)."""
    n_periods = cfg.n_steps // cfg.divisor
    ks = jnp.arange(n_periods * cfg.divisor, dtype=jnp.int32)
    noise = jax.vmap(lambda s: jax.vmap(lambda k: mjx_rollout._noise(cfg, s, k + 1, dtype))(ks))(scn)
    return jnp.swapaxes(noise.reshape(scn.n, n_periods, cfg.divisor * 2 * N_JOINTS), 0, 1)


def _repeat(x, n: int):
    """(B, ...) tiled to (n B, ...): row p B + b is row b."""
    return jnp.tile(x, (n,) + (1,) * (jnp.ndim(x) - 1))


def rollout_kernel(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios, kern) -> Carry:
    """The ``"kernel"`` form over the batch (leading axis B of ``scn``; gains shared): the final Carry."""
    cfg, scn = mjx_rollout.with_plant_latency(plant, cfg, scn)
    dtype = plant.model.dtype
    n_periods = cfg.n_steps // cfg.divisor
    carry0 = jax.vmap(lambda s: mjx_rollout.init_carry(plant, cfg, gains, s))(scn)
    g_b = jax.tree.map(lambda x: jnp.broadcast_to(x, (scn.n,) + jnp.shape(x)), gains)
    leaves = jax.tree.leaves((g_b, scn, carry0)) + [jnp.zeros(scn.n, jnp.int32),
                                                   jnp.zeros((scn.n, cfg.divisor, 2 * N_JOINTS), dtype)]
    outs = kern(kern.pack(leaves), noise_stream(cfg, scn, dtype), n_periods=n_periods)
    return jax.tree.unflatten(jax.tree.structure(carry0), kern.unpack(outs))


def sensitivities_kernel(plant: Plant, cfg: RolloutConfig, gains_of, flat, unravel, scn: Scenarios, kern):
    """Final q (B, 7) and dq/dtheta (B, 7, P) from the tangent kernel: thread p B + b runs scenario b with the
    tangent of parameter p (its initial tangents the jvp of ``init_carry``), the noise of scenario b."""
    cfg, scn = mjx_rollout.with_plant_latency(plant, cfg, scn)
    dtype = plant.model.dtype
    n_periods, batch, n_p = cfg.n_steps // cfg.divisor, scn.n, flat.size
    eye = jnp.eye(n_p, dtype=flat.dtype)

    def float_leaves(tree):
        return [x for x in jax.tree.leaves(tree) if _is_float(x)]

    def init(th):
        return jax.vmap(lambda s: mjx_rollout.init_carry(plant, cfg, gains_of(unravel(th)), s))(scn)

    gains, carry0 = gains_of(unravel(flat)), init(flat)
    dg = jax.vmap(lambda e: jax.jvp(lambda th: float_leaves(gains_of(unravel(th))), (flat,), (e,))[1])(eye)
    dc = jax.vmap(lambda e: jax.jvp(lambda th: float_leaves(init(th)), (flat,), (e,))[1])(eye)
    n = n_p * batch
    g_b = [jnp.broadcast_to(x, (n,) + jnp.shape(x)) for x in jax.tree.leaves(gains)]
    dg_b = [jnp.repeat(x, batch, axis=0) for x in dg]  # (P, ...) -> row p B + b is parameter p
    dc_b = [x.reshape((n,) + x.shape[2:]) for x in dc]  # (P, B, ...) -> row p B + b
    leaves = (g_b + [_repeat(x, n_p) for x in jax.tree.leaves(scn)] + dg_b
              + [_repeat(x, n_p) for x in jax.tree.leaves(carry0)] + dc_b
              + [jnp.zeros(n, jnp.int32), jnp.zeros((n, cfg.divisor, 2 * N_JOINTS), dtype)])
    out = kern.unpack(kern(kern.pack(leaves), noise_stream(cfg, scn, dtype), n_periods=n_periods))
    c_leaves = jax.tree.leaves(carry0)
    q = out[0][:batch]  # Carry.qpos is the first leaf
    dq_index = len(c_leaves) + [i for i, x in enumerate(c_leaves) if _is_float(x)].index(0)
    return q, jnp.moveaxis(out[dq_index].reshape((n_p, batch) + q.shape[1:]), 0, -1)


def _kernel_or_none(plant, cfg, gains, scn, tangents):
    from gen3jax.native import cuda

    try:
        return kernel_program(plant, cfg, gains, scn, tangents)
    except cuda.KernelUnavailable as err:
        import warnings

        warnings.warn(f"{err}; the xla form runs instead", KernelFallback, stacklevel=3)
        return None


def simulate(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios, engine: str = "xla"):
    """Jitted rollout after :func:`gen3jax.sim.mjx_rollout.check_batch`: ``"xla"``: ``(final Carry, Record)``;
    ``"lanes"`` and ``"kernel"``: ``(final Carry, None)``. Bad input: :class:`FusedRolloutError` (one line)."""
    if engine not in ENGINES:
        raise FusedRolloutError(f"fused rollout: engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    mjx_rollout.check_batch(cfg, scn)
    if engine == "kernel":
        kern = _kernel_or_none(plant, cfg, gains, scn, tangents=False)
        if kern is not None:
            return _kernel_jit(plant, cfg, gains, scn, kern), None
        engine = "xla"
    if engine == "xla":
        return _xla_jit(plant, cfg, gains, scn)
    prog = lanes_program(plant, cfg, gains, scn)
    return _lanes_jit(plant, cfg, gains, scn, prog), None


def final_sensitivities(plant: Plant, cfg: RolloutConfig, gains_of, theta, scn: Scenarios, engine: str = "lanes"):
    """Final joint positions and their forward-mode sensitivities to the tuned parameters.

    ``gains_of(theta)`` maps the parameters ``theta`` (a pytree, e.g. :meth:`gen3jax.tuning.params.TuneSpec.init`'s
    dict) to the gains (e.g. ``partial(spec.gains, base)``). Returns ``(q (B, 7) [rad], dq/dtheta (B, 7, P)
    [rad per unit of theta])``, P the parameters in ``jax.flatten_util.ravel_pytree`` order, by ``jax.jacfwd``:
    P tangents carried through the time loop beside the state (in the lanes form inside the same fused
    period), no stored trajectory, no rematerialisation.
    """
    flat, unravel = jax.flatten_util.ravel_pytree(theta)
    if engine not in ENGINES:
        raise FusedRolloutError(f"fused rollout: engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    mjx_rollout.check_batch(cfg, scn)
    if engine == "kernel":
        kern = _kernel_or_none(plant, cfg, gains_of(theta), scn, tangents=True)
        if kern is not None:
            return jax.jit(lambda th: sensitivities_kernel(plant, cfg, gains_of, th, unravel, scn, kern))(flat)
        engine = "xla"
    if engine == "lanes":
        prog = lanes_program(plant, cfg, gains_of(theta), scn)

        def final_q(th):
            return rollout_lanes(plant, cfg, gains_of(unravel(th)), scn, prog).qpos
    else:
        def final_q(th):
            return rollout_batch(plant, cfg, gains_of(unravel(th)), scn)[0].qpos

    return jax.jit(lambda th: (final_q(th), jax.jacfwd(final_q)(th)))(flat)


_xla_jit = jax.jit(rollout_batch, static_argnums=(1,))
_lanes_jit = jax.jit(rollout_lanes, static_argnums=(1, 4))
_kernel_jit = jax.jit(rollout_kernel, static_argnums=(1, 4))
