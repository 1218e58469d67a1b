"""The protocols of the robot backends: :class:`Robot` (every arm) and :class:`SimulatedRobot` (a simulation).

Units inside gen3jax are SI and radians; every backend converts at its own boundary (Kortex:
degrees 0-360, deg/s, reversed torque sign). The feedback type and the limit checks are in
:mod:`gen3jax.types`.
"""

from __future__ import annotations

import abc

import numpy as np

from gen3jax.types import Feedback


class Robot(abc.ABC):
    """The protocol every backend implements.

    Use it as a context manager: on leaving the block, normally, on an exception or on Ctrl-C,
    the arm is stopped (zero speed) and put back into its safe servoing mode.

    Attributes:
      model: the :class:`gen3jax.model.Model` of this arm (limits are read from it).
      dt: the backend's native period [s] (1 ms for the simulated arm and Kortex low level).
      rate_range_hz: (lowest, highest) control rate [Hz] the backend accepts in a paced run; None: any.
      mode: the backend's control path where it has several (Kortex: ``"high_level"``,
        ``"low_level_velocity"``, ``"low_level_torque"``), named in the loop's errors; None: one path.
      backend: what computes a simulated arm's plant, ``"native"`` or ``"xla"`` (the run log's
        ``plant_backend``); None for an arm of hardware.
    """

    model = None
    dt: float = 1e-3
    rate_range_hz: tuple[float, float] | None = None
    mode: str | None = None
    backend: str | None = None

    @abc.abstractmethod
    def read(self) -> Feedback:
        """The latest feedback sample (blocking until one is available)."""

    @abc.abstractmethod
    def command_velocity(self, qd) -> None:
        """Command joint speeds [rad/s], shape (7,); clipped to the limits, NaN raises SafetyError."""

    @abc.abstractmethod
    def command_torque(self, tau) -> None:
        """Command joint torques [N m], shape (7,) (low-level torque mode)."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Zero speed now and return to the safe servoing mode; must never raise.

        The loop's watchdog may call it from its own thread while the loop runs (never after
        :meth:`close`); a backend that talks to hardware serialises it with its other calls.
        """

    def fast_stop(self) -> None:
        """The fastest safe stop (asked for by a second Ctrl-C or signal); by default :meth:`stop`."""
        self.stop()

    def set_control_period(self, period_s: float) -> None:
        """The loop's control period [s], told before :meth:`open` (a backend may size its timeouts on it)."""
        del period_s  # the default backend needs nothing

    def open(self) -> Robot:
        """Connect / start; returns self."""
        return self

    def close(self) -> None:
        """Stop and release the connection."""
        self.stop()

    def __enter__(self) -> Robot:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> bool:
        self.close()
        return False


class SimulatedRobot(Robot):
    """A robot in a simulated world: its own clock, and the ground truth only a simulation knows.

    The loop runs it unpaced if asked (simulated time advances one ``dt`` per :meth:`step`, whatever
    the wall clock does), calls :meth:`step` as many times as periods ``dt`` fit one control period,
    and logs the hand and the tool of every cycle.
    """

    @abc.abstractmethod
    def step(self) -> None:
        """Advance the physics by one period ``dt`` under the held command and take the next sample."""

    @property
    @abc.abstractmethod
    def hand_force(self) -> np.ndarray:
        """The hand's force on the tool now, world frame [N], shape (3,) (zero when released)."""

    @property
    @abc.abstractmethod
    def hand_attached(self) -> bool:
        """Whether the simulated hand grips the tool now."""

    @abc.abstractmethod
    def hand_target(self) -> np.ndarray:
        """The hand's point now, world frame [m], shape (3,)."""

    @abc.abstractmethod
    def tool_position(self) -> np.ndarray:
        """The true tool-flange position now, world frame [m], shape (3,)."""
