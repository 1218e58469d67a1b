"""Running a controller on an arm: the fixed-rate loop, its watchdog, logs, metrics and plots.

- :mod:`gen3jax.runtime.loop`: ``run_loop(robot, make_controller(model, config), gains, LoopConfig(...))``.
- :mod:`gen3jax.runtime.log`: ``RunLog``, ``save_log`` (atomic ``.npz`` + JSON metadata), ``load_log``.
- :mod:`gen3jax.runtime.metrics`: effort, peak force, tracking, drift, oscillation index, limits, timing.
- :mod:`gen3jax.runtime.plots`: ``plot_run``, the figure of a run.
- :mod:`gen3jax.runtime.cache`: ``enable_compilation_cache`` (the commands call it; imports never do).
- :mod:`gen3jax.runtime.cli`: ``gen3jax demo`` and ``gen3jax drag``; ``simulate_drag`` for scripts.

Nothing is imported here, so that ``gen3jax --help`` stays quick.
"""
