"""Running a controller on an arm: the fixed-rate loop, its watchdog, logs, metrics and plots.

- :mod:`gen3jax.runtime.loop`: ``run_loop(robot, make_controller(model, config), gains, LoopConfig(...))``.
- :mod:`gen3jax.runtime.controller`: ``make_controller`` (native C or XLA), ``Controller``, ``normalize_feedback``.
- :mod:`gen3jax.runtime.checks`: the loop's checks of every feedback sample (faults, NaN, stale, plausibility).
- :mod:`gen3jax.runtime.realtime`: the pacing wait, the SCHED_FIFO policy, the stop signals, the watchdog.
- :mod:`gen3jax.runtime.result`: ``LoopResult`` (what ``run_loop`` returns), ``CycleStats``.
- :mod:`gen3jax.runtime.backend`: the native build of the controller step, with its XLA fallback.
- :mod:`gen3jax.runtime.log`: ``RunLog``, ``save_log`` (atomic ``.npz`` + JSON metadata), ``load_log``.
- :mod:`gen3jax.runtime.metrics`: every figure a command prints, one function per name.
- :mod:`gen3jax.runtime.plots`: the figures of a run (``plot_run``, ``plot_track``, ``render_gif``).
- :mod:`gen3jax.runtime.cache`: ``enable_compilation_cache`` (the commands call it; imports never do).
- :mod:`gen3jax.runtime.dispatch`: ``synchronous_cpu_dispatch``.

Nothing is imported here, so that ``gen3jax --help`` stays quick.
"""

__all__ = [
    "backend", "cache", "checks", "controller", "dispatch", "log", "loop", "metrics", "plots", "realtime", "result",
]
