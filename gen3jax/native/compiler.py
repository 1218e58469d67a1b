"""The system C compiler and the on-disk cache of the shared libraries it builds.

Compiler: ``$CC`` if set, else the first of ``cc``, ``gcc``, ``clang`` on the ``PATH``.

Flags (:data:`OPT_LEVELS`), measured on forward_dynamics (15.3k scalar operations, gcc 12, the
2-core development machine under load; compile time, then the fastest of 15 rounds of 500 calls):

=============================================  ==========  =======
flags                                           compile s   us/call
=============================================  ==========  =======
``-O0``                                         0.5         9.0
``-O1``                                         6.1         4.7
``-O2``                                         6.8         4.7
``-Os``                                         3.1         4.3
``-Os -march=native`` (``"fast"``, default)     2.3         3.4
``-O2 -march=native``                           6.7         3.3
=============================================  ==========  =======

(all but ``-O0`` with ``-fno-math-errno``). Straight-line code this long runs from the next cache
level, so small code is fast code (``-Os``); ``-march=native`` lets the compiler fuse multiply-adds
(results stay within 4e-14 of XLA's). Nothing trades IEEE semantics (no ``-ffast-math``): NaN and
infinities behave as the C source says. The statement order (depth-first from the outputs,
:func:`gen3jax.native.emit.live_nodes`) halves the register allocator's time against creation order.

Cache: ``$GEN3JAX_NATIVE_CACHE_DIR``, else ``~/.cache/gen3jax/native``. A library is stored as
``<sha256>.so``, the hash of its C source, the compiler's identity, the flags and (for
``-march=native``) the processor, so a second process finds it without compiling. Writes go
through a temporary file and an atomic rename, so concurrent builds of one library are safe.
"""

from __future__ import annotations

import concurrent.futures
import functools
import hashlib
import os
import pathlib
import platform
import shutil
import subprocess
import tempfile
import time

from gen3jax.native.errors import BuildError, CompilerNotFound

ENV_VAR = "GEN3JAX_NATIVE_CACHE_DIR"
DEFAULT_DIR = pathlib.Path("~/.cache/gen3jax/native")
OPT_LEVELS = {
    "fast": ("-Os", "-march=native", "-fno-math-errno"),
    "O0": ("-O0",),
    "O1": ("-O1", "-fno-math-errno"),
    "O2": ("-O2", "-fno-math-errno"),
    "Os": ("-Os", "-fno-math-errno"),
    "O2-native": ("-O2", "-march=native", "-fno-math-errno"),
}
"""Named flag sets; ``"fast"`` is the default (module docstring)."""
DEFAULT_OPT = "fast"
COMPILERS = ("cc", "gcc", "clang")


def cache_dir(path=None) -> pathlib.Path:
    """The cache directory for ``path`` (else the environment variable, else the default), absolute."""
    if path is None:
        path = os.environ.get(ENV_VAR) or DEFAULT_DIR
    return pathlib.Path(path).expanduser().resolve()


def find_compiler() -> str:
    """The C compiler's path; raises :class:`CompilerNotFound` with the names tried."""
    names = [os.environ["CC"]] if os.environ.get("CC") else list(COMPILERS)
    for name in names:
        found = shutil.which(name)
        if found:
            return found
    raise CompilerNotFound(f"gen3jax.native: no C compiler found (tried {', '.join(names)}; set $CC)")


@functools.lru_cache(maxsize=8)
def compiler_identity(compiler: str) -> str:
    """The first line of ``compiler --version`` (part of every cache key)."""
    try:
        out = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30, check=True)
    except (OSError, subprocess.SubprocessError) as err:
        raise CompilerNotFound(f"gen3jax.native: C compiler {compiler} does not run: {err}") from err
    return out.stdout.splitlines()[0].strip() if out.stdout else compiler


@functools.lru_cache(maxsize=1)
def processor_identity() -> str:
    """The machine and its instruction-set flags (a ``-march=native`` library runs only where they match)."""
    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features", "model name")):
                    flags += line.strip() + ";"
                    if line.startswith(("flags", "Features")):
                        break
    except OSError:
        pass
    return f"{platform.machine()};{platform.processor()};{flags}"


def flags_of(opt) -> tuple:
    """The flag tuple of an optimisation level name (:data:`OPT_LEVELS`) or an explicit sequence."""
    if isinstance(opt, str):
        if opt not in OPT_LEVELS:
            raise ValueError(f"opt_level must be one of {sorted(OPT_LEVELS)} or a sequence of flags, got {opt!r}")
        return OPT_LEVELS[opt]
    return tuple(opt)


def library_key(source: str, compiler: str, flags: tuple) -> str:
    """sha256 of the source, the compiler's identity, the flags and (for native code) the processor."""
    h = hashlib.sha256()
    for part in (source, compiler_identity(compiler), " ".join(flags)):
        h.update(part.encode())
        h.update(b"\0")
    if any(f.startswith(("-march=native", "-mcpu=native", "-mtune=native")) for f in flags):
        h.update(processor_identity().encode())
    return h.hexdigest()


def run_compiler(command: list) -> subprocess.CompletedProcess:
    """Run one compiler command (the one place a compiler runs: tests replace it)."""
    return subprocess.run(command, capture_output=True, text=True)


FILE_MARK = "\n/* ==== gen3jax.native: next file ==== */\n"
"""Separates the files of one source (:mod:`gen3jax.native.split`)."""


def compile_library(source: str, path: pathlib.Path, compiler: str, flags: tuple, jobs: int | None = None) -> float:
    """Compile ``source`` into the shared library ``path`` (atomically); returns the seconds it took.

    A source of several files (:data:`FILE_MARK`) is compiled file by file, ``jobs`` at a time
    (default: the CPU count), then linked.
    """
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    start = time.perf_counter()
    files = source.split(FILE_MARK)
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=".build-") as tmp:
        so_file = pathlib.Path(tmp) / path.name
        if len(files) == 1:
            c_file = pathlib.Path(tmp) / (path.stem + ".c")
            c_file.write_text(source)
            _run([compiler, *flags, "-shared", "-fPIC", "-o", str(so_file), str(c_file), "-lm"], so_file, flags)
        else:
            objects = []
            for k, text in enumerate(files):
                (pathlib.Path(tmp) / f"part{k}.c").write_text(text)
                objects.append(pathlib.Path(tmp) / f"part{k}.o")
            commands = [[compiler, *flags, "-fPIC", "-c", "-o", str(o), str(o.with_suffix(".c"))] for o in objects]
            with concurrent.futures.ThreadPoolExecutor(max_workers=jobs or os.cpu_count() or 1) as pool:
                list(pool.map(lambda c: _run(c, pathlib.Path(c[c.index("-o") + 1]), flags), commands))
            _run([compiler, *flags, "-shared", "-o", str(so_file), *map(str, objects), "-lm"], so_file, flags)
        os.replace(so_file, path)
    return time.perf_counter() - start


def _run(command: list, product: pathlib.Path, flags: tuple) -> None:
    try:
        done = run_compiler(command)
    except OSError as err:
        raise BuildError(f"gen3jax.native: {command[0]} did not start: {err}") from err
    if done.returncode != 0 or not product.exists():
        tail = (done.stderr or done.stdout or "").strip().splitlines()[-3:]
        raise BuildError(f"gen3jax.native: {' '.join(command[: 1 + len(flags)])} failed "
                         f"(exit {done.returncode}): {' / '.join(tail)}")
