r"""Tunable gains in log space: per joint (axis), per group, or one for all; with bounds that keep them sane.

A tuned field is its hand-set default times a positive factor,

.. math::

   g_j = b_j\, e^{\theta_{\gamma(j)}}, \qquad b_j = \max(g^{0}_j, \text{floor}), \qquad
   |\theta| \le \theta_{max},

with :math:`\gamma(j)` the group of joint j: ``"joint"`` (7 parameters), ``"group"`` (2: the big
joints 1-4 and the wrist 5-7, as :func:`gen3jax.control.joint.default_gains` sets them) or
``"all"`` (1). Positivity holds by construction, :math:`\theta = 0` are the defaults, and equal
steps in :math:`\theta` are equal ratios, which suits gains spanning decades. A zero default
(stiffness) starts from its floor. :math:`\theta` is clipped to :math:`\pm\theta_{max}` after every
optimiser step (a factor of ``exp(theta_max)`` either way), and further to the plausible range of
the field (:meth:`TuneSpec.bounds`), so every theta is a valid gains file.

Which fields a law lets tuning move, their default groupings, the fields that follow another's factor
(a dead zone's edge scales with its radius, so a true dead zone stays one), the floors of fields whose
default is 0 and the couplings that keep tuned gains valid (the Cartesian guard's rate capped at
``0.99 * 4 min(D / M)``, the passivity of its mass growth) are the law's own
(:class:`gen3jax.control.law.Tuning`, ``LAW.tuning``); the bounds are its ``LAW.bounds``. Groupings by
a field's shape: ``"each"`` (or ``"joint"``: one per entry), ``"group"`` (joints 1-4 / 5-7 of a
7-vector, translation / rotation of a 6-vector) and ``"all"``, as far as the law allows them.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from gen3jax.control.cartesian import LAW as CARTESIAN_LAW
from gen3jax.control.gains import validate_gains
from gen3jax.control.joint import LAW as JOINT_LAW
from gen3jax.control.laws import get_law, tunable_laws
from gen3jax.control.step import ControllerConfig


def tuning_of(kind: str):
    """The law named ``kind`` and its :class:`gen3jax.control.law.Tuning` (ValueError: not a law tuning can move)."""
    if kind not in tunable_laws():
        raise ValueError(f"TuneSpec: kind must be one of {tunable_laws()}, got {kind!r}")
    law = get_law(kind)
    return law, law.tuning


def group_index(kind: str, field: str, grouping: str) -> np.ndarray:
    """The group of every entry of ``field`` of law ``kind`` (an int array of its size, 1 for a scalar)."""
    shape = get_law(kind).shapes.get(field, ())
    n = int(np.prod(shape)) if shape else 1
    if grouping == "all":
        return np.zeros(n, dtype=int)
    if grouping in ("each", "joint"):
        return np.arange(n)
    if grouping == "group" and n in (6, 7):
        return np.array([0, 0, 0, 1, 1, 1] if n == 6 else [0, 0, 0, 0, 1, 1, 1])
    raise ValueError(f"TuneSpec: grouping {grouping!r} does not fit {field!r} (shape {shape}); use 'each', 'all'"
                     + (" or 'group'" if n in (6, 7) else ""))


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """Which gains are tuned and how they are grouped."""

    fields: tuple = JOINT_LAW.tuning.spec
    """(field, grouping) pairs: fields of the law's ``tuning.fields``, groupings of its ``tuning.groupings``."""
    theta_max: float = math.log(10.0)
    """Bound on |theta| (a factor of 10 either way by default)."""
    kind: str = JOINT_LAW.name
    """The law whose gains are tuned (a name of :func:`gen3jax.control.laws.tunable_laws`)."""
    caps: tuple = ()
    """Upper bounds in the gains' own units, tighter than the plausible ranges: ``(field, (cap per group or
    None, ...))`` pairs of tuned fields, e.g. ``(("damping", (30.0, None)),)`` for a Cartesian translational
    damping of at most 30 N s/m (a feel target made a bound). A cap below the default is refused: theta = 0
    (the defaults) stays inside."""

    def __post_init__(self):
        object.__setattr__(self, "fields", tuple(tuple(f) for f in self.fields))
        object.__setattr__(self, "caps", tuple((f, tuple(v)) for f, v in self.caps))
        _, tuning = tuning_of(self.kind)
        tunable, groups = tuning.fields, tuning.groupings
        seen = set()
        for item in self.fields:
            if len(item) != 2 or item[0] not in tunable or item[1] not in groups:
                raise ValueError(f"TuneSpec: each entry must be (field in {tunable}, grouping in {groups}), "
                                 f"got {item!r}")
            group_index(self.kind, *item)  # the grouping fits the field's shape
            if item[0] in seen:
                raise ValueError(f"TuneSpec: field {item[0]!r} listed twice")
            seen.add(item[0])
        if not self.fields:
            raise ValueError("TuneSpec: nothing to tune (fields is empty)")
        if not (math.isfinite(self.theta_max) and self.theta_max > 0):
            raise ValueError(f"TuneSpec: theta_max must be positive, got {self.theta_max!r}")
        groupings = dict(self.fields)
        for field, values in self.caps:
            if field not in groupings:
                raise ValueError(f"TuneSpec: caps: {field!r} is not a tuned field ({sorted(groupings)})")
            n = int(group_index(self.kind, field, groupings[field]).max()) + 1
            if len(values) != n or not all(v is None or (isinstance(v, int | float) and not isinstance(v, bool)
                                                         and math.isfinite(v) and v > 0) for v in values):
                raise ValueError(f"TuneSpec: caps: {field!r} takes {n} value(s) > 0 or null (one per group), "
                                 f"got {list(values)!r}")

    def check(self, config: ControllerConfig) -> None:
        """ValueError for gains of another law than the config's, or a field the config does not read."""
        law, tuning = tuning_of(self.kind)
        if config.law is not law:
            raise ValueError(f"TuneSpec: kind {self.kind!r} gains do not fit ControllerConfig(mode={config.mode!r})")
        for unused in tuning.unused(config):
            if any(f == unused for f, _ in self.fields):
                raise ValueError(f"TuneSpec: {unused!r} has no effect with this ControllerConfig "
                                 f"(mode={config.mode!r}, inertia={config.inertia!r})")

    def init(self, dtype=jnp.float32) -> dict:
        """theta = 0 (the defaults): ``{field: array (n_groups,)}``."""
        return {f: jnp.zeros(int(group_index(self.kind, f, g).max()) + 1, dtype) for f, g in self.fields}

    def size(self) -> int:
        """Number of tuned parameters."""
        return sum(int(group_index(self.kind, f, g).max()) + 1 for f, g in self.fields)

    def bounds(self, base) -> tuple[dict, dict]:
        """``(lo, hi)``: per field, the theta range (n_groups,) that keeps every entry within +-theta_max and
        within the field's plausible range (the law's ``bounds``, an open end moved in by 0.1 %) for every entry
        of its group."""
        law, tuning = tuning_of(self.kind)
        lo, hi = {}, {}
        for field, grouping in self.fields:
            idx = group_index(self.kind, field, grouping)
            b = np.asarray(getattr(base, field), dtype=float).reshape(-1)
            b = np.where(b > 0, b, tuning.floors.get(field, 0.0))
            bound = law.bounds[field]
            low = bound.lo * 1.001 if bound.lo_open else bound.lo
            high = bound.hi * (0.999 if bound.hi_open else 1.0)
            with np.errstate(divide="ignore"):  # 1e-12 inside: b exp(theta) at a corner rounds past its edge
                t_lo, t_hi = np.log(np.maximum(low, 0.0) / b) + 1e-12, np.log(high / b) - 1e-12
            n = int(idx.max()) + 1
            lo[field] = np.array([max(-self.theta_max, t_lo[idx == g].max()) for g in range(n)])
            hi[field] = np.array([min(self.theta_max, t_hi[idx == g].min()) for g in range(n)])
            if np.any(lo[field] > hi[field]):
                raise ValueError(f"TuneSpec: the default {field} lies outside its plausible range")
            for g, cap in enumerate(dict(self.caps).get(field, ())):
                if cap is None:
                    continue
                if np.any(b[idx == g] > cap):
                    raise ValueError(f"TuneSpec: caps: {field} {cap:g} is below its default {b[idx == g].max():g} "
                                     f"(group {g}): theta = 0, the defaults, must stay inside")
                hi[field][g] = min(hi[field][g], float(np.log(cap / b[idx == g]).min()))
        return lo, hi

    def clip(self, theta: dict, bounds: tuple[dict, dict] | None = None) -> dict:
        """theta clipped to +-theta_max, and to ``bounds`` (:meth:`bounds`) when given."""
        out = {k: jnp.clip(v, -self.theta_max, self.theta_max) for k, v in theta.items()}
        if bounds is not None:
            out = {k: jnp.clip(v, jnp.asarray(bounds[0][k], v.dtype), jnp.asarray(bounds[1][k], v.dtype))
                   for k, v in out.items()}
        return out

    def gains(self, base, theta: dict):
        """The gains of ``theta`` (traceable; differentiable w.r.t. theta)."""
        _, tuning = tuning_of(self.kind)
        changes = {}
        for field, grouping in self.fields:
            b = getattr(base, field)
            b = jnp.where(b > 0, b, tuning.floors.get(field, 0.0))
            factor = jnp.exp(theta[field][group_index(self.kind, field, grouping)].astype(b.dtype))
            changes[field] = b * factor.reshape(jnp.shape(b))
            if field in tuning.linked:
                changes[tuning.linked[field]] = getattr(base, tuning.linked[field]) * factor.reshape(jnp.shape(b))
        return tuning.constrain(base._replace(**changes))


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


CARTESIAN_FIELDS = CARTESIAN_LAW.tuning.spec
"""The default fields of the Cartesian law (11 parameters: two groups for mass, damping and deadband)."""


def law_spec(kind: str, fields=None, theta_max: float = math.log(10.0)) -> TuneSpec:
    """A :class:`TuneSpec` of the law ``kind``; ``fields`` None: the law's default ``tuning.spec``."""
    _, tuning = tuning_of(kind)
    return TuneSpec(fields=tuning.spec if fields is None else fields, theta_max=theta_max, kind=kind)


def cartesian_spec(fields=CARTESIAN_FIELDS, theta_max: float = math.log(10.0)) -> TuneSpec:
    """A :class:`TuneSpec` of the Cartesian law (:func:`law_spec`)."""
    return law_spec(CARTESIAN_LAW.name, fields, theta_max)


def checked_gains(spec: TuneSpec, base, theta: dict):
    """:meth:`TuneSpec.gains` on concrete values, validated (ValueError naming the field)."""
    g = spec.gains(base, theta)
    validate_gains(g)
    return g
