"""Run logs: the arrays of one drag run in an ``.npz`` file with JSON metadata, saved atomically.

A log holds one row per control cycle (:data:`FIELDS` gives the name, per-row shape, unit and
meaning of each array) and a metadata dict (robot, controller, rates, gains, statistics, why the
run stopped): plain JSON, stored in the archive as the string array ``"meta_json"`` so that loading
never needs pickle. A cycle whose sample repeats the previous one (a missed frame: same time stamp)
has ``fresh`` 0; :func:`fresh_rows` gives the rows of new samples, whose time stamps increase.

Saving writes a temporary file in the target's directory, flushes it to disk and renames it onto
the target with ``os.replace``: a reader sees either the old file or the complete new one, never a
half-written log (a crash mid-save leaves at most a stray ``.*.npz.tmp`` file, which git ignores).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from gen3jax.files import json_safe, write_atomic

LOG_FORMAT = "gen3jax.runlog"
LOG_VERSION = 1

FIELDS = {
    "t": ((), "s", "feedback time stamp"),
    "q": ((7,), "rad", "measured joint positions"),
    "qd": ((7,), "rad/s", "measured joint speeds"),
    "tau": ((7,), "N m", "measured joint torques (joint-axis sign)"),
    "command": ((7,), "rad/s or N m", "command sent (meta['output'] says which); 0 once stopped"),
    "fault": ((), "1", "fault flags of the feedback (gen3jax.types.FAULT_*)"),
    "fresh": ((), "1", "1 when the cycle's sample was new, 0 when the backend handed on its previous one "
                       "(same time stamp: a missed frame); a recording keeps only fresh rows"),
    "hand_force": ((3,), "N", "hand force on the tool, world frame (NaN where unknown: real arm)"),
    "hand_position": ((3,), "m", "scripted hand point, world frame (NaN where unknown)"),
    "hand_attached": ((), "1", "1 while the hand grips the tool, 0 released (NaN where unknown)"),
    "tool_position": ((3,), "m", "tool-flange position, world frame"),
    "cycle_us": ((), "us", "control compute of the cycle: read, controller step, command"),
    "busy_us": ((), "us", "all work of the cycle: control, physics steps (simulated arm), logging"),
    "late_us": ((), "us", "wake-up after the cycle's deadline (0 when not paced)"),
}
"""name -> (per-row shape, unit, meaning)."""


@dataclasses.dataclass
class RunLog:
    """The arrays of a run (each with a leading axis of n cycles) and its JSON metadata."""

    arrays: dict
    """name -> numpy array, shape (n,) + FIELDS[name][0]."""
    meta: dict = dataclasses.field(default_factory=dict)
    """JSON-serialisable metadata."""

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def __len__(self) -> int:
        return int(len(self.arrays["t"])) if "t" in self.arrays else 0

    @classmethod
    def empty(cls, n: int, meta: dict | None = None) -> RunLog:
        """A log of n rows of every :data:`FIELDS` array, filled with NaN (to be written row by row)."""
        arrays = {name: np.full((n,) + shape, np.nan) for name, (shape, _, _) in FIELDS.items()}
        return cls(arrays, dict(meta or {}))

    def truncated(self, n: int) -> RunLog:
        """The first n rows (copies, so the preallocated buffers can be dropped)."""
        return RunLog({k: v[:n].copy() for k, v in self.arrays.items()}, dict(self.meta))


def fresh_rows(log: RunLog) -> np.ndarray:
    """Indices of the rows whose sample was new (``fresh`` 1; every row of a log written before it existed)."""
    fresh = log.arrays.get("fresh")
    if fresh is None:
        return np.arange(len(log))
    return np.flatnonzero(np.asarray(fresh) > 0.5)


def save_log(path, log: RunLog) -> pathlib.Path:
    """Write ``log`` to ``path`` (an ``.npz`` archive) atomically; returns the path.

    NaN/inf in the metadata are stored as null (:func:`json_safe`).

    Raises:
      ValueError: metadata that JSON cannot hold, or arrays of different lengths.
    """
    path = pathlib.Path(path)
    lengths = {name: len(a) for name, a in log.arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"run log: arrays must share their first dimension, got {lengths}")
    try:
        meta_text = json.dumps(json_safe({"format": LOG_FORMAT, "version": LOG_VERSION, **log.meta}), allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ValueError(f"run log {path}: metadata is not JSON-serialisable ({err})") from err
    arrays = {k: np.asarray(v) for k, v in log.arrays.items()}
    # *.npz.tmp: git ignores the temporary file
    return write_atomic(path, lambda f: np.savez(f, meta_json=np.array(meta_text), **arrays), suffix=".npz.tmp")


def load_log(path) -> RunLog:
    """Read a log written by :func:`save_log`.

    Raises:
      FileNotFoundError: no such file.
      ValueError: not a gen3jax run log, or a newer version.
    """
    with np.load(pathlib.Path(path), allow_pickle=False) as data:
        if "meta_json" not in data.files:
            raise ValueError(f"run log {path}: no metadata (not a gen3jax run log)")
        meta = json.loads(str(data["meta_json"]))
        arrays = {k: data[k] for k in data.files if k != "meta_json"}
    if meta.pop("format", None) != LOG_FORMAT:
        raise ValueError(f"run log {path}: not a gen3jax run log")
    version = meta.pop("version", None)
    if not isinstance(version, int) or not 1 <= version <= LOG_VERSION:
        raise ValueError(f"run log {path}: unsupported version {version!r} (this gen3jax reads 1-{LOG_VERSION})")
    return RunLog(arrays, meta)
