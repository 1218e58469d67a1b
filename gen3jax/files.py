"""Atomic file writes: a reader sees the old file or the complete new one, never half of one.

Every file gen3jax writes (run logs, teach files, gains, tuning results and checkpoints) goes
through :func:`write_atomic`: a temporary file in the target's directory (``.NAME-*.tmp``, which
git ignores), flushed to disk, then renamed onto the target with ``os.replace``. A crash mid-write
leaves at most the temporary file. :func:`read_text` reads an input file with errors that name it.
"""

from __future__ import annotations

import math
import os
import pathlib
import tempfile
from collections.abc import Callable

import numpy as np

__all__ = ["json_safe", "read_text", "write_atomic", "write_text_atomic"]


def write_atomic(path, write: Callable, suffix: str = ".tmp") -> pathlib.Path:
    """Call ``write(binary_file)`` on a temporary file, then move it onto ``path``; returns the path.

    The parent folder is created. On any exception (Ctrl-C included) the temporary file is removed
    and the target is left as it was.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.stem + "-", suffix=suffix, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path, text: str) -> pathlib.Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    return write_atomic(path, lambda f: f.write(text.encode("utf-8")))


def read_text(path, what: str = "file") -> str:
    """The UTF-8 text of the input file ``path``; ``what`` names it in errors (``"gains file"``).

    Raises:
      FileNotFoundError: no such file; OSError: a folder or an unreadable file; ValueError: not UTF-8 text.
      Each message is one line, ``WHAT PATH: problem``.
    """
    p = pathlib.Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} {path}: no such file") from None
    except IsADirectoryError:
        raise IsADirectoryError(f"{what} {path}: is a folder, not a file") from None
    except UnicodeDecodeError:
        raise ValueError(f"{what} {path}: not a text file (not UTF-8)") from None
    except OSError as err:
        raise OSError(f"{what} {path}: cannot be read ({err.strerror or err})") from None


def json_safe(value):
    """``value`` with NaN/inf floats replaced by None (JSON has no NaN), NumPy scalars made Python."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
