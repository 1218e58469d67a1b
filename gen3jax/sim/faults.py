"""Faults on the feedback path, as pure JAX: latency, jitter, dropped packets, torque spikes, NaN readings.

A sample is a :class:`gen3jax.types.Feedback` of arrays (t, q, qd, tau, fault). Each period
:func:`fault_step` takes the sample the arm measured and returns the sample the controller gets:

1. Corruption at the source: with probability ``spike_prob`` one joint's torque gets a spike of
   +-``spike_nm``; with probability ``nan_prob`` one joint's position or torque reads NaN. A
   corrupted packet stays corrupted when it is delayed or repeated.
2. Transport: the packet delivered is the one from ``latency + U{0..jitter}`` periods ago. Packets
   never go back in time: one older than the last delivered is discarded, as a client does.
3. Loss: with probability ``drop_prob`` nothing arrives this period.
4. When nothing new arrives the last sample is repeated (its time stamp shows its age) and after
   ``stale_after`` consecutive periods without a new sample the flag ``FAULT_STALE`` is raised.
   NaN readings are flagged ``FAULT_NAN`` at delivery (:func:`gen3jax.types.kortex_feedback`).

:class:`FaultConfig` is a frozen dataclass of plain numbers, all off by default. Only the buffer
length (``latency + jitter``) and whether any fault is on are static for ``jit``; the probabilities
and magnitudes enter as traced arrays (:func:`fault_arrays`), so changing them does not recompile.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from gen3jax.types import FAULT_NONE, FAULT_STALE, Feedback


@dataclasses.dataclass(frozen=True)
class FaultConfig:
    """Feedback faults (all off by default)."""

    latency: int = 0
    """Fixed delay of every packet [periods] (1 ms each on the simulated arm)."""
    jitter: int = 0
    """Extra random delay, uniform in 0..jitter [periods]."""
    drop_prob: float = 0.0
    """Probability that a packet is lost."""
    stale_after: int = 3
    """Consecutive periods without a new sample after which the feedback is flagged stale."""
    spike_prob: float = 0.0
    """Probability of a torque spike in a sample."""
    spike_nm: float = 20.0
    """Torque spike magnitude [N m]."""
    nan_prob: float = 0.0
    """Probability of a NaN reading (one joint's position or torque) in a sample."""
    seed: int | None = None
    """Seed of the fault random stream; None: derived from the robot's seed."""

    def __post_init__(self):
        for name in ("latency", "jitter", "stale_after"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0 or (name == "stale_after" and v < 1):
                raise ValueError(f"{name}: must be an integer >= {1 if name == 'stale_after' else 0}, got {v!r}")
        for name in ("drop_prob", "spike_prob", "nan_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}: must be a probability in [0, 1], got {v!r}")
        if not (self.spike_nm >= 0.0 and self.spike_nm < float("inf")):
            raise ValueError(f"spike_nm: must be a finite non-negative torque [N m], got {self.spike_nm!r}")

    @property
    def active(self) -> bool:
        """Whether any fault is on (static: an inactive config compiles to the identity)."""
        return bool(self.latency or self.jitter or self.drop_prob or self.spike_prob or self.nan_prob)

    @property
    def depth(self) -> int:
        """Number of past samples kept: latency + jitter + 1."""
        return self.latency + self.jitter + 1

    @property
    def shape(self) -> FaultShape:
        """The static part, :class:`FaultShape` (configs of equal shape share compiled code)."""
        return FaultShape(depth=self.depth, active=self.active)


class FaultShape(NamedTuple):
    """The static part of a :class:`FaultConfig` (what ``jit`` specialises on)."""

    depth: int
    """Number of past samples kept."""
    active: bool
    """Whether any fault is on."""


class FaultArrays(NamedTuple):
    """The traced numbers of a :class:`FaultConfig` (shapes ())."""

    latency: Any
    jitter: Any
    drop_prob: Any
    stale_after: Any
    spike_prob: Any
    spike_nm: Any
    nan_prob: Any


class FaultState(NamedTuple):
    """Fault state: a shift register of past samples and the last delivered one."""

    buffer: Feedback
    """Past samples, newest first: each field with a leading axis of length ``depth``."""
    last: Feedback
    """The sample delivered last period."""
    last_age: Any
    """Age of ``last`` [periods], int32 shape ()."""
    missed: Any
    """Consecutive periods without a new sample, int32 shape ()."""
    key: Any
    """jax.random key (None where the caller supplies the draws)."""


_COUNT_MAX = 1 << 20  # counters saturate here: exact in a float32 state vector, far beyond stale_after


def fault_arrays(config: FaultConfig, dtype=None) -> FaultArrays:
    """The traced numbers of ``config``."""
    if dtype is None:
        dtype = jnp.zeros(()).dtype
    i32 = jnp.int32
    return FaultArrays(
        latency=jnp.asarray(config.latency, i32),
        jitter=jnp.asarray(config.jitter, i32),
        drop_prob=jnp.asarray(config.drop_prob, dtype),
        stale_after=jnp.asarray(config.stale_after, i32),
        spike_prob=jnp.asarray(config.spike_prob, dtype),
        spike_nm=jnp.asarray(config.spike_nm, dtype),
        nan_prob=jnp.asarray(config.nan_prob, dtype),
    )


def fault_init(shape: FaultShape | FaultConfig, fa: FaultArrays, sample: Feedback, key) -> FaultState:
    """Initial state: the buffer filled with ``sample`` (the arm's first measurement), which counts
    as delivered ``latency`` periods old."""
    sample = jax.tree.map(jnp.asarray, sample)
    buffer = jax.tree.map(lambda x: jnp.broadcast_to(x, (shape.depth,) + jnp.shape(x)), sample)
    zero = jnp.asarray(0, jnp.int32)
    age = jnp.asarray(fa.latency, jnp.int32)
    return FaultState(buffer=buffer, last=sample, last_age=age, missed=zero, key=key)


N_UNIFORMS = 8  # uniform draws per period: spike, spike joint, spike sign, NaN, NaN joint, NaN field, delay, drop


def fault_uniforms(key, n_samples: int | None = None, dtype=None):
    """Uniform [0, 1) draws for :func:`fault_step`: shape (8,), or (n_samples, 8)."""
    if dtype is None:
        dtype = jnp.zeros(()).dtype
    shape = (N_UNIFORMS,) if n_samples is None else (n_samples, N_UNIFORMS)
    return jax.random.uniform(key, shape, dtype=dtype)


def _index(u, n):
    """A uniform draw in [0, 1) as an integer in 0..n-1 (n may be traced)."""
    return jnp.clip(jnp.floor(u * n), 0, n - 1).astype(jnp.int32)


def _corrupt(fa: FaultArrays, sample: Feedback, u) -> Feedback:
    n = sample.tau.shape[-1]
    joints = jnp.arange(n)
    spike = (u[0] < fa.spike_prob) & (joints == _index(u[1], n))
    sign = jnp.where(u[2] < 0.5, 1.0, -1.0).astype(sample.tau.dtype)
    tau = sample.tau + jnp.where(spike, sign * fa.spike_nm, 0.0)
    hit = (u[3] < fa.nan_prob) & (joints == _index(u[4], n))
    in_q = u[5] < 0.5
    q = jnp.where(hit & in_q, jnp.nan, sample.q)
    tau = jnp.where(hit & ~in_q, jnp.nan, tau)
    return sample._replace(q=q, tau=tau)


def fault_step(shape: FaultShape | FaultConfig, fa: FaultArrays, state: FaultState, sample: Feedback, u=None):
    """One period of the feedback path.

    Args:
      shape: the static :class:`FaultShape` (or the :class:`FaultConfig` itself).
      fa: its traced numbers, :func:`fault_arrays`.
      state: :class:`FaultState`.
      sample: what the arm measured this period (``fault`` int32).
      u: optional uniform draws, shape (8,) (:func:`fault_uniforms`); None: drawn from
        ``state.key``, which is then advanced.

    Returns:
      state: new :class:`FaultState`.
      delivered: the :class:`Feedback` the controller receives, ``fault`` OR-ed with FAULT_STALE
        when stale.
    """
    if not shape.active:
        return state, sample
    key = state.key
    if u is None:  # static: whether the caller supplies the draws
        key, sub = jax.random.split(key)
        u = fault_uniforms(sub, dtype=sample.tau.dtype)
    sample = _corrupt(fa, sample, u)
    buffer = jax.tree.map(lambda b, x: jnp.concatenate([x[None], b[:-1]], axis=0), state.buffer, sample)
    last_age = state.last_age + 1
    delay = jnp.clip(fa.latency + _index(u[6], fa.jitter + 1), 0, shape.depth - 1)
    candidate = jax.tree.map(lambda b: b[delay], buffer)
    dropped = u[7] < fa.drop_prob
    fresh = (delay < last_age) & ~dropped
    last = jax.tree.map(lambda c, o: jnp.where(fresh, c, o), candidate, state.last)
    last_age = jnp.minimum(jnp.where(fresh, delay, last_age), _COUNT_MAX).astype(jnp.int32)
    missed = jnp.minimum(jnp.where(fresh, 0, state.missed + 1), _COUNT_MAX).astype(jnp.int32)
    stale = missed >= fa.stale_after
    flags = jnp.asarray(last.fault, jnp.int32) | jnp.where(stale, FAULT_STALE, FAULT_NONE)
    new_state = FaultState(buffer=buffer, last=last, last_age=last_age, missed=missed, key=key)
    return new_state, last._replace(fault=flags)
