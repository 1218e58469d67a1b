"""Sessions: what a person does with the arm, as library functions (no argparse here).

- :mod:`~gen3jax.sessions.drag`: drag-and-drop, the Cartesian admittance by default, on the simulated arm
  (:func:`simulate_drag`) or any arm (:func:`guide`); the per-run feel figures (:func:`feel_figures`).
- :mod:`~gen3jax.sessions.track`: a waypoint task that yields to a push and returns.
- :mod:`~gen3jax.sessions.teach`: guide and repeat (save a recording, replay a teach file).

The command line (:mod:`gen3jax.cli`), the notebooks and the experiments call these.
"""

from gen3jax.sessions.drag import DEFAULT_MODE, drag_gains, feel_figures, guide, simulate_drag
from gen3jax.sessions.teach import replay_report, save_recording, simulate_replay
from gen3jax.sessions.track import HandPush, default_task, push_hand, run_interrupt, simulate_track

__all__ = [
    "DEFAULT_MODE",
    "HandPush",
    "default_task",
    "drag_gains",
    "feel_figures",
    "guide",
    "push_hand",
    "replay_report",
    "run_interrupt",
    "save_recording",
    "simulate_drag",
    "simulate_replay",
    "simulate_track",
]
