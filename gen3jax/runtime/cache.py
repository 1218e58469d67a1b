"""The persistent JAX compilation cache, switched on by the commands (never as an import side effect).

Compiling the controller step takes tens of seconds on a small CPU; with the cache on, a second
``gen3jax demo`` or ``gen3jax drag`` loads the executable from disk instead. Every executable is
cached, however quick its compilation and however small it is (``min_compile_time_secs = 0``,
``min_entry_size_bytes = 0``), because on this toolkit's hot paths even the small ones are paid
at every start of a run.

Directory: the ``path`` argument, else ``$GEN3JAX_CACHE_DIR``, else ``~/.cache/gen3jax/jax``.
The cache is an optimisation only: a directory that cannot be created or written (read-only home,
a file in its place) raises OSError before anything is switched on, and the commands then run
without it after one warning line (:func:`gen3jax.cli.common.setup`).
"""

from __future__ import annotations

import os
import pathlib
import tempfile

import jax

ENV_VAR = "GEN3JAX_CACHE_DIR"
DEFAULT_DIR = pathlib.Path("~/.cache/gen3jax/jax")


def cache_dir(path=None) -> pathlib.Path:
    """The directory :func:`enable_compilation_cache` would use for ``path`` (expanded, absolute)."""
    if path is None:
        path = os.environ.get(ENV_VAR) or DEFAULT_DIR
    return pathlib.Path(path).expanduser().resolve()


def enable_compilation_cache(path=None) -> pathlib.Path:
    """Switch the persistent compilation cache on; returns the directory it uses (created if missing).

    Call it before the first ``jit`` compilation you want cached. Calling it again with another
    directory moves the cache there (JAX opens its cache once per process, so it is reset).

    Raises:
      OSError: the directory cannot be created or written (the JAX configuration is then unchanged).
    """
    try:
        directory = cache_dir(path)
    except RuntimeError as err:  # "~" with no home directory
        raise OSError(f"cache directory: {err}") from err
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory):  # writable? (a read-only cache would warn at every compile)
            pass
    except OSError as err:
        raise OSError(f"cache directory {directory}: {err.strerror or err}") from err
    previous = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    if previous is not None and pathlib.Path(previous).expanduser().resolve() != directory:
        # JAX binds its file cache to the first directory it sees; a move needs a reset. There is
        # no public API for that in jax 0.6, hence the private module (guarded: a missing one only
        # means the old directory stays in use for this process).
        try:
            from jax._src import compilation_cache as _cc

            _cc.reset_cache()
        except (ImportError, AttributeError):  # pragma: no cover - depends on the jax version
            pass
    return directory
