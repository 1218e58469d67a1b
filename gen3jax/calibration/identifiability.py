"""Which parameter combinations a motion did not see, in words.

The input is an orthonormal basis of the unseen directions (from the singular vectors of the fit's
prior-free Jacobian, :mod:`gen3jax.calibration.fit`) with their standard errors. Directions no motion
can see form a subspace whose basis the SVD picks arbitrarily; its reduced row-echelon form reads:
each vector is one "pivot" parameter and what it trades against, e.g. ``link_1.Izz - 0.14 armature_1``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["STRUCTURAL_STD", "describe_unseen", "sparse_basis", "terms"]

STRUCTURAL_STD = 1e6  # a combination with a larger standard error (normalised) is invisible to any motion


def sparse_basis(N) -> np.ndarray:
    """A basis of span(N) (P, k) in reduced row-echelon form: each vector is 1 on its own pivot parameter and 0
    on the others' (Gauss-Jordan on N^T with the largest pivot first), so each reads as one parameter and what
    it trades against."""
    R = np.array(N.T, float)
    pivots = []
    for r in range(R.shape[0]):
        masked = np.abs(R[r:]).copy()
        masked[:, pivots] = 0.0
        i, c = np.unravel_index(int(np.argmax(masked)), masked.shape)
        R[[r, r + i]] = R[[r + i, r]]
        R[r] /= R[r, c]
        others = np.arange(R.shape[0]) != r
        R[others] -= np.outer(R[others, c], R[r])
        pivots.append(c)
    R[np.abs(R) < 1e-9] = 0.0
    return R.T


def terms(v, names, limit: int = 6) -> str:
    """The largest components of v as text, ``a name + b name ...`` (at most ``limit``, |v_k| >= 0.01 max)."""
    order = [k for k in np.argsort(-np.abs(v), kind="stable") if abs(v[k]) >= 0.01 * np.abs(v).max()]
    text = " ".join(f"{'-' if v[k] < 0 else '+'} {abs(v[k]):.2g} {names[k]}" for k in order[:limit])
    more = f" (and {len(order) - limit} smaller terms)" if len(order) > limit else ""
    return text.lstrip("+ ") + more


def describe_unseen(V, std, names) -> tuple:
    """Words for the unseen directions V (P, k) with standard errors std (k,) [normalised units]."""
    structural = std > STRUCTURAL_STD
    out = []
    for v in sparse_basis(V[:, structural]).T:
        pivot = int(np.argmax(v == 1.0))
        if np.count_nonzero(v) == 1:
            out.append(f"{names[pivot]}: not seen at all")
        else:
            out.append(f"not seen: {terms(v, names)}")
    for v, s in sorted(zip(V[:, ~structural].T, std[~structural], strict=True), key=lambda x: -x[1]):
        out.append(f"poorly seen (std {s:.2g}, normalised units): {terms(v, names)}")
    return tuple(out)
