r"""Tunable admittance gains in log space: per joint, per group of joints, or one for all.

A tuned field is its hand-set default times a positive factor,

.. math::

   g_j = b_j\, e^{\theta_{\gamma(j)}}, \qquad b_j = \max(g^{0}_j, \text{floor}), \qquad
   |\theta| \le \theta_{max},

with :math:`\gamma(j)` the group of joint j: ``"joint"`` (7 parameters), ``"group"`` (2: the big
joints 1-4 and the wrist 5-7, as :func:`gen3jax.control.gains.default_gains` sets them) or
``"all"`` (1). Positivity holds by construction, :math:`\theta = 0` are the defaults, and equal
steps in :math:`\theta` are equal ratios, which suits gains spanning decades. A zero default
(stiffness) starts from its floor. :math:`\theta` is clipped to :math:`\pm\theta_{max}` after every
optimiser step (a factor of ``exp(theta_max)`` either way).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from gen3jax.control.admittance import ControllerConfig
from gen3jax.control.gains import AdmittanceGains, validate_gains
from gen3jax.model.types import N_JOINTS

TUNABLE = ("inertia", "inertia_scale", "damping", "stiffness", "deadband", "cutoff_hz")
GROUPS = {
    "joint": np.arange(N_JOINTS),
    "group": np.array([0, 0, 0, 0, 1, 1, 1]),
    "all": np.zeros(N_JOINTS, dtype=int),
}
FLOORS = {"stiffness": 0.5}
"""Base value [N m/rad] of a field whose default is 0."""


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """Which gains are tuned and how they are grouped."""

    fields: tuple = (("inertia", "group"), ("damping", "joint"), ("stiffness", "all"), ("deadband", "group"),
                     ("cutoff_hz", "all"))
    """(field, grouping) pairs; fields of :data:`TUNABLE`, groupings of :data:`GROUPS`."""
    theta_max: float = math.log(10.0)
    """Bound on |theta| (a factor of 10 either way by default)."""

    def __post_init__(self):
        object.__setattr__(self, "fields", tuple(tuple(f) for f in self.fields))
        seen = set()
        for item in self.fields:
            if len(item) != 2 or item[0] not in TUNABLE or item[1] not in GROUPS:
                raise ValueError(f"TuneSpec: each entry must be (field in {TUNABLE}, grouping in {tuple(GROUPS)}), "
                                 f"got {item!r}")
            if item[0] in seen:
                raise ValueError(f"TuneSpec: field {item[0]!r} listed twice")
            seen.add(item[0])
        if not self.fields:
            raise ValueError("TuneSpec: nothing to tune (fields is empty)")
        if not (math.isfinite(self.theta_max) and self.theta_max > 0):
            raise ValueError(f"TuneSpec: theta_max must be positive, got {self.theta_max!r}")

    def check(self, config: ControllerConfig) -> None:
        """ValueError for a field the controller config does not read."""
        unused = {"diagonal": "inertia_scale", "scaled_m": "inertia"}[config.inertia]
        if any(f == unused for f, _ in self.fields):
            raise ValueError(f"TuneSpec: {unused!r} has no effect with ControllerConfig(inertia={config.inertia!r})")

    def init(self, dtype=jnp.float32) -> dict:
        """theta = 0 (the defaults): ``{field: array (n_groups,)}``."""
        return {f: jnp.zeros(int(GROUPS[g].max()) + 1, dtype) for f, g in self.fields}

    def clip(self, theta: dict) -> dict:
        return {k: jnp.clip(v, -self.theta_max, self.theta_max) for k, v in theta.items()}

    def gains(self, base: AdmittanceGains, theta: dict) -> AdmittanceGains:
        """The gains of ``theta`` (traceable; differentiable w.r.t. theta)."""
        changes = {}
        for field, grouping in self.fields:
            b = getattr(base, field)
            b = jnp.where(b > 0, b, FLOORS.get(field, 0.0))
            changes[field] = b * jnp.exp(theta[field][GROUPS[grouping]].astype(b.dtype))
        return base._replace(**changes)


def theta_to_json(theta: dict) -> dict:
    return {k: np.asarray(v, float).tolist() for k, v in theta.items()}


def theta_from_json(spec: TuneSpec, d: dict, dtype=jnp.float32) -> dict:
    """theta from :func:`theta_to_json` output; ValueError if it does not fit ``spec``."""
    ref = spec.init(dtype)
    if set(d) != set(ref):
        raise ValueError(f"theta: fields {sorted(d)} do not match the spec's {sorted(ref)}")
    out = {k: jnp.asarray(np.asarray(d[k], float), dtype) for k in ref}
    for k in ref:
        if out[k].shape != ref[k].shape or not bool(jnp.all(jnp.isfinite(out[k]))):
            raise ValueError(f"theta: {k} must be {ref[k].shape[0]} finite numbers, got {d[k]!r}")
    return out


def checked_gains(spec: TuneSpec, base: AdmittanceGains, theta: dict) -> AdmittanceGains:
    """:meth:`TuneSpec.gains` on concrete values, validated (ValueError naming the field)."""
    g = spec.gains(base, theta)
    validate_gains(g)
    return g
