r"""Rules of ``cholesky`` and ``triangular_solve``: the Cholesky solve written out element by element.

Cholesky (lower, reading the lower triangle, as LAPACK ``potrf``), column by column:

.. math::

   L_{jj} = \sqrt{A_{jj} - \textstyle\sum_{k<j} L_{jk}^2}, \qquad
   L_{ij} = \big(A_{ij} - \textstyle\sum_{k<j} L_{ik} L_{jk}\big) / L_{jj} \quad (i > j),

the sums taken left to right. A matrix that is not positive definite gives a NaN pivot; as JAX
does on the CPU, every entry is then NaN (each is tainted by the last pivot, which every earlier
pivot reaches). Triangular solves are forward or back substitution in ``trsm``'s order
(:math:`x_i = (b_i - \sum_k T_{ik} x_k) / T_{ii}`), right-side and transposed forms reduced to it.

``eigh``: cyclic Jacobi rotations, a fixed number of sweeps (:func:`jacobi_sweeps`: no trip count
that depends on the data), then a sorting network. The eigenvalues agree with LAPACK's to rounding;
an eigenvector may come out with the opposite sign.
"""

from __future__ import annotations

import itertools

import numpy as np

from gen3jax.native import arrays
from gen3jax.native.errors import UnsupportedPrimitive
from gen3jax.native.graph import Tainted
from gen3jax.native.rules import RULES
from gen3jax.native.values import Node


def _cholesky_matrix(g, dtype, a):
    n = a.shape[0]
    apply = g.apply
    L = np.empty((n, n), object)
    L[...] = 0.0
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s = apply("sub", dtype, s, apply("mul", dtype, L[j, k], L[j, k]))
        L[j, j] = apply("sqrt", dtype, s)
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s = apply("sub", dtype, s, apply("mul", dtype, L[i, k], L[j, k]))
            L[i, j] = apply("div", dtype, s, L[j, j])
    last = g.materialize(L[n - 1, n - 1]) if n else 0.0
    if n:
        L[n - 1, n - 1] = last
    if type(last) is Node:
        flag = g.leaf(last)
        for i, j in itertools.product(range(n), range(n)):
            v = L[i, j]
            if v is not last:
                L[i, j] = Tainted(v.base, v.poison | flag) if type(v) is Tainted else Tainted(v, flag)
    return L


def _cholesky(g, params, args, out_avals):
    x = args[0]
    dtype = np.dtype(out_avals[0].dtype)
    data = x.objects()
    out = np.empty(data.shape, object)
    for b in itertools.product(*map(range, data.shape[:-2])):
        out[b] = _cholesky_matrix(g, dtype, data[b])
    return [arrays.from_objects(dtype, out)]


def _solve_lower(g, dtype, T, B, lower: bool, unit: bool):
    """X with T X = B by substitution, T (m, m) lower or upper triangular, B (m, n)."""
    m, n = B.shape
    X = np.empty((m, n), object)
    apply = g.apply
    order = range(m) if lower else range(m - 1, -1, -1)
    for j in range(n):
        for i in order:
            s = B[i, j]
            ks = range(i) if lower else range(m - 1, i, -1)
            for k in ks:
                s = apply("sub", dtype, s, apply("mul", dtype, X[k, j], T[i, k]))
            X[i, j] = s if unit else apply("div", dtype, s, T[i, i])
    return X


def _triangular_solve(g, params, args, out_avals):
    a, b = args
    dtype = np.dtype(out_avals[0].dtype)
    A, B = a.objects(), b.objects()
    out = np.empty(B.shape, object)
    for idx in itertools.product(*map(range, B.shape[:-2])):
        T, rhs, lower = A[idx], B[idx], params["lower"]
        if params["transpose_a"]:
            T, lower = T.T, not lower
        if not params["left_side"]:  # X op(A) = B  <=>  op(A)^T X^T = B^T
            T, rhs, lower = T.T, rhs.T, not lower
        X = _solve_lower(g, dtype, T, rhs, lower, params["unit_diagonal"])
        out[idx] = X if params["left_side"] else X.T
    return [arrays.from_objects(dtype, out)]


def jacobi_sweeps(n: int) -> int:
    """Cyclic Jacobi sweeps for an (n, n) matrix: 6 up to 8 x 8 (5 reach 3e-15 of the largest
    eigenvalue on 6 x 6 Gram matrices of random and near-singular Jacobians), one more per doubling."""
    return 6 + max(0, int(np.ceil(np.log2(max(n, 1)))) - 3)


def _eigh_matrix(g, dtype, a, lower: bool, sort: bool):
    """Eigenvalues (ascending if ``sort``) and eigenvectors (columns) of a symmetric matrix by cyclic Jacobi."""
    n = a.shape[0]
    apply = g.apply
    A = np.empty((n, n), object)
    for i, j in itertools.product(range(n), range(n)):
        A[i, j] = a[max(i, j), min(i, j)] if lower else a[min(i, j), max(i, j)]
    V = np.empty((n, n), object)
    V[...] = 0.0
    for i in range(n):
        V[i, i] = 1.0
    for _ in range(jacobi_sweeps(n)):
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = A[p, q]
                theta = apply("div", dtype, apply("sub", dtype, A[q, q], A[p, p]), apply("mul", dtype, apq, 2.0))
                sign = apply("select", dtype, apply("lt", np.dtype(np.bool_), theta, 0.0), 1.0, -1.0)
                root = apply("sqrt", dtype, apply("add", dtype, apply("mul", dtype, theta, theta), 1.0))
                t = apply("div", dtype, sign, apply("add", dtype, apply("abs", dtype, theta), root))
                t = apply("select", dtype, apply("eq", np.dtype(np.bool_), apq, 0.0), t, 0.0)
                c = apply("rsqrt", dtype, apply("add", dtype, apply("mul", dtype, t, t), 1.0))
                s = apply("mul", dtype, t, c)
                shift = apply("mul", dtype, t, apq)
                A[p, p] = apply("sub", dtype, A[p, p], shift)
                A[q, q] = apply("add", dtype, A[q, q], shift)
                A[p, q] = A[q, p] = apply("mul", dtype, apq, 0.0)

                def rotate(x, y, c=c, s=s):  # (c x - s y, s x + c y)
                    return (apply("sub", dtype, apply("mul", dtype, c, x), apply("mul", dtype, s, y)),
                            apply("add", dtype, apply("mul", dtype, s, x), apply("mul", dtype, c, y)))

                for r in range(n):
                    if r != p and r != q:
                        A[r, p], A[r, q] = rotate(A[r, p], A[r, q])
                        A[p, r], A[q, r] = A[r, p], A[r, q]
                    V[r, p], V[r, q] = rotate(V[r, p], V[r, q])
    w = [A[i, i] for i in range(n)]
    if sort:  # a bubble network: the same comparisons whatever the values
        for end in range(n - 1, 0, -1):
            for j in range(end):
                swap = apply("gt", np.dtype(np.bool_), w[j], w[j + 1])

                def order(x, y, swap=swap):  # (min, max) of the pair by the comparison of the eigenvalues
                    return apply("select", dtype, swap, x, y), apply("select", dtype, swap, y, x)

                w[j], w[j + 1] = order(w[j], w[j + 1])
                for r in range(n):
                    V[r, j], V[r, j + 1] = order(V[r, j], V[r, j + 1])
    values = np.empty(n, object)
    values[:] = w
    return V, values


def _eigh(g, params, args, out_avals):
    """Eigenvectors (columns; signs may differ from LAPACK's) and eigenvalues of symmetric matrices."""
    x = args[0]
    n = x.shape[-1]
    subset = params.get("subset_by_index")
    if subset is not None and tuple(subset) not in ((0, n), (0, -1), (-1, -1)):
        raise UnsupportedPrimitive("eigh", "subset_by_index")
    dtype = np.dtype(out_avals[1].dtype)
    data = x.objects()
    vectors, values = np.empty(data.shape, object), np.empty(data.shape[:-1], object)
    for b in itertools.product(*map(range, data.shape[:-2])):
        V, w = _eigh_matrix(g, dtype, data[b], params.get("lower", True), params.get("sort_eigenvalues", True))
        vectors[b], values[b] = V, w
    return [arrays.from_objects(out_avals[0].dtype, vectors), arrays.from_objects(dtype, values)]


RULES.update(cholesky=_cholesky, triangular_solve=_triangular_solve, eigh=_eigh)
