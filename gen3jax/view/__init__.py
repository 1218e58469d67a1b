"""The browser twin (``gen3jax view``): the SimArm in real time behind a web page (viser), dragged with the mouse.

- :mod:`~gen3jax.view.twin`: the live twin, the SimArm under :func:`gen3jax.runtime.loop.run_loop` on its own
  thread, its settings, stop and snapshots (no viser);
- :mod:`~gen3jax.view.scene`: the arm's geometry from the model's MJCF and its poses;
- :mod:`~gen3jax.view.page`: the page (imports viser: ``pip install "gen3jax[view]"``);
- :mod:`~gen3jax.view.watch`: the real arm watched (``drag``/``teach --robot IP --view``): snapshots of a run the
  page does not own, and its stop (no viser); :mod:`~gen3jax.view.watch_page`: its page (viser).
"""

from gen3jax.view.twin import FAULTS, RATES_HZ, Snapshot, Twin, TwinError, TwinSettings, check_settings
from gen3jax.view.watch import ArmWatch, WatchSnapshot

__all__ = ["FAULTS", "RATES_HZ", "ArmWatch", "Snapshot", "Twin", "TwinError", "TwinSettings", "WatchSnapshot",
           "check_settings"]
