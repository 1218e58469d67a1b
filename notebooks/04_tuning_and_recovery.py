# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Batched MJX rollouts: disturbance recovery and gradient tuning
#
# The closed loop of the simulated arm (Kortex-like servo, torque sensors, feedback delay, the
# simulated hand, a push on one link, and the same admittance controller as the real-time loop)
# runs in MJX, vmapped over scenarios and differentiable w.r.t. the gains. This notebook draws a
# few scenarios, looks at one rollout, runs a small recovery study, and takes gradient steps on the
# gains. `QUICK = True` in the first cell shrinks every size to the quick-check shapes of the test
# suite (`gen3jax.sim.scenarios.QUICK`, 0.6 s; the notebook test sets it and the kernel loads the
# suite's compiled programs from the persistent cache).

# %% tags=["parameters"]
QUICK = False  # True: the small sizes of the test suite (tests/test_notebooks.py sets it)

# %%
import dataclasses

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from gen3jax.control.joint import default_gains
from gen3jax.model import gen3
from gen3jax.runtime.cache import enable_compilation_cache
from gen3jax.sim import mjx_rollout, scenarios
from gen3jax.tuning import gradient, optimize, params
from gen3jax.tuning import recovery as recover

enable_compilation_cache()
model = gen3()
plant = mjx_rollout.make_plant(model)
gains = default_gains(model)

# %% [markdown]
# ## Scenarios
# A seeded distribution: the hand grips the tool and moves it a few centimetres, then one push hits
# a link; delays, noise and hand stiffness vary. The same seed gives the same batch.

# %%
dist = scenarios.QUICK if QUICK else scenarios.ScenarioDist()
scn = scenarios.sample(dist, 3 if QUICK else 8, seed=0, model=model)
print("push [N]", np.round(np.asarray(scn.push.force_n), 1), "links", np.asarray(scn.push.link) + 1,
      "hand stiffness [N/m]", np.round(np.asarray(scn.hand.stiffness)))

# %% [markdown]
# ## One batched rollout
# `simulate` vmaps the closed loop over the scenarios; every record has axes (scenario, time).

# %%
cfg = mjx_rollout.RolloutConfig(n_steps=round(dist.horizon_s / 1e-3), max_delay=int(dist.delay[1]))  # 1 ms periods
_, rec = mjx_rollout.simulate(plant, cfg, gains, scn)
t = (np.arange(cfg.n_steps) + 1) * 1e-3
err = np.linalg.norm(np.asarray(rec.W_p_T) - np.asarray(rec.W_p_H), axis=-1)
fig, ax = plt.subplots(figsize=(7, 3))
for i in range(scn.n):
    ax.plot(t, 1e3 * err[i], label=f"scenario {i}")
ax.axvspan(float(scn.push.onset_s[0]), float(scn.push.onset_s[0] + scn.push.duration_s[0]), color="grey", alpha=0.2)
ax.set(xlabel="t [s]", ylabel="tool - hand [mm]", title="Following the hand, then a push (scenario 0 shaded)")
ax.legend()
plt.show()

# %% [markdown]
# ## A recovery study
# Pushes on the hand-held arm; per-scenario deviation, recovery time, overshoot, peak joint speed,
# limit violations and success, then a summary.

# %%
study_dist = dataclasses.replace(scenarios.QUICK, hand_amplitude=(0.0, 0.0)) if QUICK else recover.RECOVERY_DIST
study = recover.run_study(model, n=3 if QUICK else 32, seed=0, dist=study_dist)
print(recover.table(study, rows=5))

# %% [markdown]
# ## Gradient tuning
# The loss (tracking, effort, oscillation, smooth recovery time, limits, a stability-margin
# penalty) is differentiated through the rollouts; Adam with global-norm clipping moves the gains
# in log space, with truncated back-propagation every `chunk` periods.

# %%
spec = params.TuneSpec()  # inertia (group), damping (joint), stiffness, deadband (group), cut-off: 13 parameters
chunk = cfg.n_steps // 2 if QUICK else 100
problem = optimize.Problem(
    cfg=mjx_rollout.RolloutConfig(n_steps=cfg.n_steps, max_delay=cfg.max_delay, chunk=chunk, remat=True), spec=spec)
train = scenarios.take(scn, slice(0, 2)) if QUICK else scn
(loss0, aux0), grad = optimize.value_and_grad(problem, plant, gains, spec.init(jnp.float64), train)
print(f"loss at the defaults {float(loss0):.4g}; d loss / d theta:",
      {k: np.round(np.asarray(v), 3).tolist() for k, v in grad.items()})
hist = gradient.adam(problem, plant, gains, train, iterations=2 if QUICK else 15, lr=0.05, progress=False)
print("training loss per iteration:", np.round(hist.loss, 4))
tuned = params.checked_gains(spec, gains, hist.theta)
print("damping [N m s/rad]:", np.round(np.asarray(gains.damping), 2), "->", np.round(np.asarray(tuned.damping), 2))
