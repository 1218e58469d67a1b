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
# # Interrupting a task, and guide and repeat
#
# The Gen3 runs a joint-space task; a person pushes it; it yields (admittance), waits until the
# hand has let go, returns within its limits and goes on. Then a person guides it through a
# motion, and it repeats it. Everything runs on the simulated arm (CPU MuJoCo at 1 kHz, a
# Kortex-like speed servo, noisy torque sensors) with the standard runner.
#
# `QUICK = True` in the first cell runs a short version (the test suite does).

# %% tags=["parameters"]
QUICK = False  # True: the small sizes of the test suite (tests/test_notebooks.py sets it)

# %%
import io
import os
import tempfile

import gen3jax

gen3jax.enable_float64()

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, display

from gen3jax.control import detect, teach, trajectory
from gen3jax.model import gen3, pose
from gen3jax.runtime.cache import enable_compilation_cache
from gen3jax.runtime.plots import plot_track
from gen3jax.sessions.teach import simulate_replay
from gen3jax.sessions.track import HandPush, default_task, simulate_track

enable_compilation_cache()  # compiled programs are loaded from disk on the next run
model = gen3()


def show(fig):
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=80)
    plt.close(fig)
    display(Image(data=png.getvalue()))


# %% [markdown]
# ## A time-parameterised task
#
# Waypoints are joined rest to rest by synchronised minimum-jerk segments whose duration is set by the
# slowest joint; the profile is a pure `jnp` function of time, so it runs inside the jitted step.

# %%
waypoints = np.asarray(default_task()[:2] if QUICK else default_task())
lim = trajectory.limits(model)  # half the arm's speed and half of 5 rad/s^2
traj = trajectory.from_waypoints(model, waypoints, lim)
t = jnp.linspace(0.0, float(traj.t[-1]), 1000)
q, qd, qdd = jax.vmap(lambda x: trajectory.evaluate(traj, x))(t)
V, A = trajectory.peaks(traj)
print("segment ends [s]:", np.round(np.asarray(traj.t), 3))
print("peak speed / limit:", np.round(np.asarray(V / lim.qd_max), 3))
print("peak accel / limit:", np.round(np.asarray(A / lim.qdd_max), 3))
fig, axes = plt.subplots(1, 3, figsize=(13, 3), constrained_layout=True)
for ax, y, name in zip(axes, (q, qd, qdd), ("q [rad]", "qd [rad/s]", "qdd [rad/s^2]"), strict=True):
    ax.plot(t, y)
    ax.set(xlabel="t [s]", ylabel=name)
show(fig)

# %% [markdown]
# ## Detection with hysteresis, on a synthetic residual
#
# Contact after N samples in a row above the entry level, release after the hold time with every
# joint below the (lower) exit level.

# %%
p = detect.detector_params(model, enter=2.0, exit_ratio=0.5, detect_s=0.005, hold_s=0.1)
x = np.zeros((600, 7))
x[100:300, 1] = 3.0 * np.sin(np.linspace(0, np.pi, 200))  # a push on joint 2
x[150:153, 4] = 5.0  # a spike on joint 5: too short to count
state, active = detect.detector_init(), []
step = jax.jit(detect.detector_step)
for xk in x:
    state = step(p, state, xk)
    active.append(bool(state.active))
fig, ax = plt.subplots(figsize=(8, 2.5), constrained_layout=True)
ax.plot(np.abs(x).max(axis=1), label="max |residual| [N m]")
ax.axhline(2.0, color="r", ls="--", label="entry")
ax.axhline(1.0, color="g", ls="--", label="exit")
ax.plot(np.array(active) * 3.5, label="contact")
ax.set_xlabel("sample (1 ms)")
ax.legend(fontsize=7)
show(fig)

# %% [markdown]
# ## Interrupting the Gen3: a push during fast motion
#
# The simulated hand grabs the moving tool at 1.2 s and presses 15 N (nominal) for half a second.

# %%
result, metrics, params = simulate_track(model, traj, [HandPush(1.2, 15.0)], duration_s=float(traj.t[-1]) + 2.5)
for key in ("detect_latency_ms", "false_positives", "max_deviation_m", "return_time_s", "limit_violations",
            "track_rms_rad", "peak_force_N", "finished"):
    print(f"{key:20s} {metrics[key]}")
show(plot_track(result.log, model, params))

# %% [markdown]
# ## Guide and repeat
#
# A recording while dragging (here: a synthetic one, the arm moved through a raised-cosine motion with
# sensor noise), processed (trim, zero-phase smoothing, resampling, time scaling), saved, loaded with
# validation, and replayed after an approach move from Retract (the quick run starts at Home, where
# the recording does).

# %%
rng = np.random.default_rng(0)
T = 2.5 if QUICK else 5.0
tt = np.arange(0.0, T, 1e-3)
u = np.clip((tt - 0.5) / (T - 1.0), 0, 1)
amp = np.array([0.3, 0.2, 0.3, -0.25, 0.3, 0.3, 0.5])
q_rec = pose("home") + (0.5 - 0.5 * np.cos(np.pi * u))[:, None] * amp + 1e-3 * rng.standard_normal((len(tt), 7))
qd_rec = np.gradient(q_rec, tt, axis=0)
rec = teach.Recording(tt, q_rec, qd_rec, np.zeros_like(q_rec))
traj_t, arrays, info = teach.process(model, rec, lim)
path = os.path.join(tempfile.mkdtemp(), "motion.npz")
teach.save_teach(path, model, arrays, info, teach.ProcessConfig())
print(info)
start = "home" if QUICK else "retract"  # the quick run starts where the recording does: no approach move
result, report, params = simulate_replay(model, path, 1.0, q0=start, tail_s=0.3)
print({k: report[k] for k in ("replay_rms_rad", "approach_s", "replay_s", "limit_violations", "finished")})
show(plot_track(result.log, model, params, title=f"approach from {start}, then the replay"))

# %% [markdown]
# A bad file is refused with a clear error, before anything moves:

# %%
with open(path, "rb") as f:
    data = f.read()
bad = path.replace(".npz", "_truncated.npz")
with open(bad, "wb") as f:
    f.write(data[: len(data) // 2])
try:
    teach.load_teach(bad, model)
except teach.TeachFileError as err:
    print(err)
