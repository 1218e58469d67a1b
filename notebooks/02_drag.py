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
# # Drag to move: the Cartesian admittance on the simulated arm
#
# A simulated hand grips the tool flange through a spring (1000 N/m) and a damper, and follows the
# scripted path `push_pull_hold_release`: grip, push 10 cm forward, pull back to 10 cm behind the
# start, hold, let go at 5 s. The arm feels the hand only through its joint torque sensors (noise
# and a drifting offset included) and is moved by joint-speed commands through a Kortex-like servo,
# as the real arm is. The controller is the default drag mode, the Cartesian admittance at the tool
# (`ControllerConfig(mode="cartesian")`: a virtual mass and damper for the tool's translation and
# rotation, the same in every direction, the elbow held in the null space); `mode="admittance"` is
# the joint-space law and `mode="paper"` the report's P-law. It is the one pure step
# `make_step(model, config)` that also runs on the real arm; the runner
# (`gen3jax.runtime.loop.run_loop`) calls it once per 1 ms cycle.
#
# The same run is `gen3jax demo` on the command line. `QUICK = True` in the first cell shortens it
# (the test suite does).

# %% tags=["parameters"]
QUICK = False  # True: the small sizes of the test suite (tests/test_notebooks.py sets it)

# %%
import gen3jax

gen3jax.enable_float64()  # before any array is made

import io

import numpy as np
from IPython.display import Image, display

from gen3jax.model import gen3
from gen3jax.runtime.cache import enable_compilation_cache
from gen3jax.runtime.plots import plot_run
from gen3jax.sessions.drag import DEFAULT_MODE, simulate_drag

enable_compilation_cache()  # compiling the controller takes tens of seconds once, then it is cached
DURATION = 2.5 if QUICK else 7.0  # s of simulated time (the small run stops after the push)
model = gen3()

# %% [markdown]
# ## One drag run
#
# Not paced: simulated time advances 1 ms per cycle as fast as the machine allows, and the
# controller's compute is still timed per cycle.

# %%
result, summary = simulate_drag(DEFAULT_MODE, "push_pull_hold_release", DURATION, model=model, seed=0)
fig = plot_run(result.log, model, summary=summary)  # a matplotlib figure (Agg backend: no window)
png = io.BytesIO()
fig.savefig(png, format="png", dpi=90)
display(Image(data=png.getvalue()))

# %% [markdown]
# The figures of merit (`gen3jax.runtime.metrics`): effort is the impulse the hand spends
# (the integral of |F| dt), tracking the RMS distance between tool and hand while gripping, drift
# the tool motion while nobody touches it (after a 0.5 s settle following a release), the release
# motion the tool's travel from the release instant, the ripple of the force while the hand holds
# still, the oscillation index the share of the hand force's power in 2-10 Hz. A figure the run
# cannot measure (no release in the short run) prints as "-".

# %%
for key in ("effort_Ns", "peak_force_N", "tracking_rms_m", "drift_m", "release_motion_m", "ripple_N",
            "stop_time_s", "oscillation_index", "limit_violations", "cycle_median_us", "cycle_p99_us"):
    value = summary.get(key)
    print(f"{key:18s} {'-':>10s}" if value is None else f"{key:18s} {value:10.4g}")

# %% [markdown]
# ## Where the arm goes near its limits
#
# The elbow (joint 4) starts 0.3 rad from its lower limit at "home". Near a limit the controller
# only brakes the commanded speed toward it (to zero at the limit) and never pushes the arm away,
# so a released arm stays where it was dropped; the joint speeds stay under the controller's cap.

# %%
a = result.log.arrays
q4 = a["q"][:, 3]
margin = q4 - float(np.asarray(model.q_lower)[3])
speed_share = np.abs(a["qd"]) / np.asarray(model.qd_max)
print(f"joint 4 distance to its lower limit: {margin.min():.3f} rad at the closest")
print(f"largest joint speed: {speed_share.max():.2f} of the limit")
