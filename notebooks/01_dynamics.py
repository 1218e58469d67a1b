# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Dynamics of the Kinova Gen3: M, C, G by autodiff, checked against finite differences
#
# gen3jax writes the arm's kinetic and potential energy once, from the forward kinematics of
# the model pytree, and gets everything else by automatic differentiation:
#
# $$M = \frac{\partial^2 K}{\partial \dot q^2}, \qquad
#   C(q,\dot q)\,\dot q = \frac{\partial^2 K}{\partial \dot q\,\partial q}\dot q - \frac{\partial K}{\partial q},
#   \qquad G = \frac{\partial U}{\partial q}, \qquad M\ddot q + C\dot q + G = \tau.$$
#
# The report this project grows from computed C and G by finite differences instead. Here we
# compare the two on the real arm and look at how the finite-difference error depends on the
# step. `QUICK = True` in the first cell runs it with fewer samples (the test suite does).

# %% tags=["parameters"]
QUICK = False  # True: the small sizes of the test suite (tests/test_notebooks.py sets it)

# %%
import io

import gen3jax

gen3jax.enable_float64()  # before any array is made: the comparison is a float64 one

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, display

from gen3jax import dynamics
from gen3jax.model import gen3, pose
from gen3jax.runtime.cache import enable_compilation_cache
from gen3jax.verify import compare, reference

enable_compilation_cache()  # compiled programs are loaded from disk on the next run
N_STATES = 3 if QUICK else 20
model = gen3("v12")  # Kinova's V12 parameters, table mount, g = 9.81 m/s^2

# %% [markdown]
# ## M, C qd and G at the "home" pose
#
# The functions take `(model, q, ...)`; `jax.jit` compiles them once for the shapes.

# %%
mass_matrix = jax.jit(dynamics.mass_matrix)
coriolis = jax.jit(dynamics.coriolis)
gravity = jax.jit(dynamics.gravity)

q = pose("home")
qd = np.array([0.5, -0.3, 0.2, 0.4, -0.6, 0.3, 0.1])  # rad/s
np.set_printoptions(precision=4, suppress=True, linewidth=120)
M = np.asarray(mass_matrix(model, q))
print("M(q) [kg m^2]:\n", M)
print("eigenvalues of M:", np.linalg.eigvalsh(M))
print("C(q, qd) qd [N m]:", np.asarray(coriolis(model, q, qd)))
print("G(q) [N m]:       ", np.asarray(gravity(model, q)))

# %% [markdown]
# ## Autodiff against the report's finite differences
#
# `gen3jax.verify.reference` is an independent NumPy implementation: M from the link
# Jacobians, C qd and G by central differences with step δ. Central differences have a
# truncation error ∝ δ² and a round-off error ∝ ε/δ, so the error against δ is V-shaped.

# %%
states = compare.random_states(model, N_STATES, seed=0)  # seeded, within the joint limits
# The jitted single-state functions from above, called per state (no new compilation).
ad_M = np.stack([mass_matrix(model, x) for x in states.q])
ad_C = np.stack([coriolis(model, x, v) for x, v in zip(states.q, states.qd, strict=True)])
ad_G = np.stack([gravity(model, x) for x in states.q])
print("M: relative error of the Jacobian formula", compare.errors(reference.mass_matrix(model, states.q), ad_M)[1])

deltas = np.logspace(-1, -11, 21)
err_c, err_g = [], []
for d in deltas:
    cycle = reference.fd_control_cycle(model, states.q, states.qd, states.tau, delta=d)
    err_c.append(compare.errors(cycle.Cqd, ad_C)[1])
    err_g.append(compare.errors(cycle.G, ad_G)[1])
best = int(np.argmin(err_c))
print(f"best step for C qd: delta = {deltas[best]:.1e}, relative error {err_c[best]:.1e}")

# %%
fig, ax = plt.subplots(figsize=(6, 4))
ax.loglog(deltas, err_c, "o-", label="C(q, qd) qd")
ax.loglog(deltas, err_g, "s-", label="G(q)")
ax.loglog(deltas, deltas**2, "k:", label="δ² (truncation)")
ax.loglog(deltas, 1e-16 / deltas, "k--", label="ε/δ (round-off)")
ax.set_xlabel("finite-difference step δ")
ax.set_ylabel("max error / max |autodiff|")
ax.set_title(f"Finite differences against autodiff, {N_STATES} random states")
ax.legend()
ax.grid(True, which="both", alpha=0.3)
fig.tight_layout()
buffer = io.BytesIO()
fig.savefig(buffer, format="png", dpi=100)  # the Agg canvas renders without a display
plt.close(fig)
display(Image(buffer.getvalue()))

# %% [markdown]
# At the best step finite differences agree with autodiff to about 1e-10; autodiff has no step
# to choose and agrees with MuJoCo and Pinocchio to round-off (run `gen3jax verify`).

# %%
assert err_c[best] < 1e-8 and err_g[int(np.argmin(err_g))] < 1e-8
