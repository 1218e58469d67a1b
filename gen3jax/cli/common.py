"""What every command shares: the one-line parser, flag and path checks, setup, errors, output, the robot.

A usage error (a bad flag, a bad value, an unreadable or invalid input file, an output path that
cannot be written) is reported before anything runs as ``gen3jax CMD: <what is wrong and what is
allowed>`` with exit status 2; a failure while running (the arm refused, the run stopped) as the same
one line with exit status 1. No command prints a traceback for an error a user can cause.

Flag values are checked by the argparse ``type`` functions below (:func:`integer`, :func:`real`,
:func:`finite`), output paths by :func:`output_file` and :func:`output_folder` before a run starts:
an output file's folder must exist, except folders under ``runs/`` (the default output root), which
are created. The arm a command runs on, real (``--robot IP``) or simulated, is :func:`robot_from_args`'s.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import re
import sys
import tempfile

from gen3jax.types import Gen3jaxError

EXIT_USAGE = 2
EXIT_FAILURE = 1
EXIT_INTERRUPTED = 130  # the shell's status for Ctrl-C
OUTPUT_ROOT = "runs"
"""Default output folder (git-ignored), relative to the working directory; missing folders under it are created."""

MAX_DURATION_S = 600.0
"""Longest run a command accepts [s]: ten minutes (a 1 kHz log of 600 s is about 0.3 GB)."""
SIM_RATE_DIVISORS = 100
"""The simulated arm runs at 1000/n Hz, n = 1..100 (1000 Hz down to 10 Hz)."""
HIGH_LEVEL_RATES_HZ = (10.0, 100.0)
"""Real arm, Kortex high level: joint-speed commands at 10-100 Hz (about 40 Hz is what it sustains)."""
LOW_LEVEL_RATE_HZ = 1000.0
"""Real arm, Kortex low level: the cyclic 1 kHz loop, nothing else."""
SEED_MAX = 2**32 - 1


class CommandError(Gen3jaxError):
    """An error a command reports in one line; ``status`` is its exit status (2: usage, 1: run time)."""

    def __init__(self, message: str, status: int = EXIT_USAGE):
        super().__init__(message)
        self.status = status


def one_line(text) -> str:
    """``text`` as one line (newlines and runs of spaces collapsed)."""
    return " ".join(str(text).split())


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line: ``gen3jax CMD: message`` (exit status 2)."""

    def error(self, message: str):
        print(f"{self.prog}: {one_line(message)}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


# --- argparse types: each returns the parsed value or raises ArgumentTypeError with the allowed range ----------


def _interval(lo, hi, lo_open: bool, hi_open: bool, unit: str) -> str:
    text = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    return f"{text} {unit}" if unit else text


def integer(lo: int, hi: int):
    """An argparse ``type``: an integer in [lo, hi]."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi}], got {text!r}")
        return value

    parse.__name__ = "integer"
    return parse


def real(lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False, unit: str = ""):
    """An argparse ``type``: a finite number in the interval lo..hi (ends open or closed), ``unit`` for the message."""
    allowed = _interval(lo, hi, lo_open, hi_open, unit)

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        inside = math.isfinite(value) and (lo < value if lo_open else lo <= value) and (
            value < hi if hi_open else value <= hi)
        if not inside:
            raise argparse.ArgumentTypeError(f"must be a number in {allowed}, got {text!r}")
        return value

    parse.__name__ = "number"
    return parse


def finite(text: str) -> float:
    """An argparse ``type``: any finite number."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


_HOST_LABEL = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?")
ROBOT_PORTS_HINT = "the ports are Kortex's own, TCP 10000 and UDP 10001"


def robot_address(text: str) -> str:
    """An argparse ``type``: the arm's address, an IPv4 dotted quad (four octets 0-255) or a host name (RFC 1123:
    labels of letters, digits and inner hyphens, 1-63 characters, 253 in all); returns it unchanged.

    Refused with what is allowed: '' , ``999.999.1.1``, ``192.168.1`` (all-digit names are IPv4 addresses),
    ``host:port`` and IPv6 (with a hint: the ports are fixed), spaces, underscores.
    """
    def refuse(why: str):
        raise argparse.ArgumentTypeError(f"{why}, got {text!r}")

    if not text or not text.strip():
        refuse("must be the arm's IPv4 address (e.g. 192.168.1.10) or host name")
    if ":" in text:
        refuse("an address alone, without a port or brackets (IPv6 is not used by the Gen3; "
               f"{ROBOT_PORTS_HINT})")
    labels = text.removesuffix(".").split(".")
    if all(label.isdigit() for label in labels):
        if len(labels) != 4 or not all(label.isascii() and int(label) <= 255 for label in labels):
            refuse("an IPv4 address has four numbers 0-255 separated by dots (e.g. 192.168.1.10)")
        return text
    if len(text) > 253 or not all(_HOST_LABEL.fullmatch(label) for label in labels):
        refuse("must be an IPv4 address or a host name of letters, digits, dots and inner hyphens "
               "(labels of 1-63 characters)")
    return text


robot_address.__name__ = "address"
DURATION = real(0.0, MAX_DURATION_S, lo_open=True, unit="s")
SEED = integer(0, SEED_MAX)
FRACTION = real(0.0, 1.0, lo_open=True)
RATE = real(HIGH_LEVEL_RATES_HZ[0], LOW_LEVEL_RATE_HZ, unit="Hz")
WATCHDOG_PERIODS = real(1.0, 50.0)


def control_rate(rate, robot, kortex_mode: str) -> float:
    """The control rate [Hz] of a run: ``rate`` (None: the default) checked against the arm that runs it.

    Simulated arm (``robot`` None): 1000/n Hz, n = 1..:data:`SIM_RATE_DIVISORS` (default 1000).
    Real arm: high level in :data:`HIGH_LEVEL_RATES_HZ` (default 40), low level exactly 1000 Hz.

    Raises:
      CommandError: a rate the arm cannot run at (status 2).
    """
    if robot is None:
        if rate is None:
            return LOW_LEVEL_RATE_HZ
        n = LOW_LEVEL_RATE_HZ / rate
        if abs(n - round(n)) > 1e-9 * n or not 1 <= round(n) <= SIM_RATE_DIVISORS:
            raise CommandError(f"--rate {rate:g}: the simulated arm runs at 1000/n Hz, n = 1..{SIM_RATE_DIVISORS} "
                               f"(1000, 500, 333.33.., 250, 200, ... 10)")
        return rate
    if kortex_mode == "high_level":
        lo, hi = HIGH_LEVEL_RATES_HZ
        if rate is None:
            return 40.0
        if not lo <= rate <= hi:
            raise CommandError(f"--rate {rate:g}: the real arm's high-level path runs at {lo:g}-{hi:g} Hz")
        return rate
    if rate is not None and rate != LOW_LEVEL_RATE_HZ:
        raise CommandError(f"--rate {rate:g}: the real arm's {kortex_mode} path runs at {LOW_LEVEL_RATE_HZ:g} Hz only")
    return LOW_LEVEL_RATE_HZ


# --- paths: checked before a run, so a recording is never lost to a bad name ----------------------------------


def _under_output_root(folder: pathlib.Path) -> bool:
    root = (pathlib.Path.cwd() / OUTPUT_ROOT).resolve()
    try:
        folder.absolute().resolve().relative_to(root)
    except ValueError:
        return folder.absolute().resolve() == root
    return True


def _check_folder(folder: pathlib.Path, flag: str, path) -> None:
    """``folder`` exists (or may be created under ``runs/``) and a file can be created in it."""
    existing = folder
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise CommandError(f"{flag} {path}: {existing} is a file, not a folder")
    if existing != folder and not _under_output_root(folder):
        raise CommandError(f"{flag} {path}: folder {folder} does not exist (create it first)")
    try:  # a real probe: permissions, read-only file systems and root alike
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as err:
        raise CommandError(f"{flag} {path}: folder {existing} is not writable ({err.strerror or err})") from None


def _limit(folder: pathlib.Path, name: str, fallback: int) -> int:
    while not os.path.exists(folder) and folder != folder.parent:  # os.path: False for a name too long, too
        folder = folder.parent
    try:
        return int(os.pathconf(folder, name))
    except (OSError, ValueError):
        return fallback


PARTIAL_MARK = ".partial"
"""What :func:`partial_name` adds to a file name."""
FOLDER_ROOM = 64
"""Bytes kept free for the names a command writes inside an output folder (``gains_tuned.json``, ...)."""


def check_name_length(path, flag: str, extra: int = len(PARTIAL_MARK)) -> None:
    """Refuse an output ``path`` the file system would refuse at save time: a component longer than its
    NAME_MAX, the last one once ``extra`` bytes are added (the ``.partial`` of a run that stopped early), or the
    whole path longer than PATH_MAX; a NUL byte. Checked before a run, so no recording is lost to its name.

    Raises:
      CommandError (status 2).
    """
    p = pathlib.Path(path)
    if "\0" in str(path):
        raise CommandError(f"{flag} {path!r}: a file name cannot hold a NUL byte")
    absolute = p.absolute()
    name_max = _limit(absolute.parent, "PC_NAME_MAX", 255)
    path_max = _limit(absolute.parent, "PC_PATH_MAX", 4096)
    for k, part in enumerate(absolute.parts):
        size = len(os.fsencode(part)) + (extra if k == len(absolute.parts) - 1 else 0)
        if size > name_max:
            more = f" with the {extra} bytes of {PARTIAL_MARK}" if k == len(absolute.parts) - 1 and extra else ""
            raise CommandError(f"{flag} {one_line(path)[:60]}...: the name {part[:24]}... is {size} bytes{more}, "
                               f"longer than the {name_max} this file system allows")
    if (size := len(os.fsencode(str(absolute))) + extra) >= path_max:
        raise CommandError(f"{flag} {one_line(path)[:60]}...: the path is {size} bytes, longer than the "
                           f"{path_max - 1} this system allows")


def output_file(path, flag: str, suffix: str) -> pathlib.Path:
    """Check that ``path`` can be written as a ``suffix`` file (e.g. ``".png"``); returns it as a Path.

    Raises:
      CommandError: a name too long for the file system (its ``.partial`` form included: :func:`check_name_length`),
        a folder, another suffix, a missing or unwritable folder (status 2).
    """
    check_name_length(path, flag)
    p = pathlib.Path(path)
    if p.is_dir():
        raise CommandError(f"{flag} {path}: is a folder; give a file name ending in {suffix}")
    if p.suffix.lower() != suffix:
        raise CommandError(f"{flag} {path}: must be a {suffix} file name")
    if p.exists() and not p.is_file():
        raise CommandError(f"{flag} {path}: exists and is not a regular file")
    _check_folder(p.parent, flag, path)
    return p


def output_folder(path, flag: str) -> pathlib.Path:
    """Check that ``path`` is a folder that exists or can be created and written; returns it as a Path.

    Raises:
      CommandError: a name too long for the file system (room kept for the files inside), a file, a missing or
        unwritable parent (status 2).
    """
    check_name_length(path, flag, 0)
    check_name_length(pathlib.Path(path) / ("x" * 16), flag, FOLDER_ROOM - 16)
    p = pathlib.Path(path)
    if p.exists() and not p.is_dir():
        raise CommandError(f"{flag} {path}: is a file, not a folder")
    if p.is_dir():
        _check_folder(p, flag, path)
    else:
        _check_folder(p.parent, flag, path)
    return p


def partial_name(path) -> pathlib.Path:
    """``NAME.partial.SUFFIX`` beside ``path``: where a run that stopped early writes its result."""
    p = pathlib.Path(path)
    return p.with_name(f"{p.stem}{PARTIAL_MARK}{p.suffix}")


# --- running a command -------------------------------------------------------------------------------------------


def command_name(args) -> str:
    """``gen3jax CMD`` (``gen3jax bench NAME`` for a benchmark) of parsed ``args``."""
    name = getattr(args, "command", None) or ""
    if name == "bench" and getattr(args, "bench_command", None):
        name = f"bench {args.bench_command}"
    return f"gen3jax {name}".strip()


def run_command(args) -> int:
    """Call ``args.func(args)``; an error a user can cause becomes one line on stderr and its status (with
    ``--json`` also ``{"start_failed": line, "status": status}`` on stdout: one JSON document whatever happens)."""
    try:
        return int(args.func(args) or 0)
    except CommandError as err:
        status, text = err.status, one_line(err)
    except (Gen3jaxError, ValueError, OSError) as err:
        status, text = EXIT_FAILURE, one_line(err)
    except ImportError as err:  # kortex_api missing (robot.kortex_session.KortexNotInstalledError) or broken
        status, text = EXIT_FAILURE, import_problem(err)
    except KeyboardInterrupt:
        status, text = EXIT_INTERRUPTED, "interrupted"
    print(f"{command_name(args)}: {text}", file=sys.stderr)
    if getattr(args, "json", False):  # --json: one JSON document on stdout, a failed start included
        print_json({"start_failed": text, "status": status})
    return status


def import_problem(err: ImportError) -> str:
    """One line for a package that does not import: kortex_api's with the install steps, any other's name."""
    cause = err.__cause__ or err
    if "kortex" in str(err).lower():
        return one_line(f"Kinova's kortex_api does not import ({type(cause).__name__}: {cause}); install it as the "
                        "README's real-arm section says: pip install protobuf==3.20.3 deprecated, then pip install "
                        "--no-deps Kinova's kortex_api-2.x wheel")
    return one_line(f"a package does not import ({type(cause).__name__}: {cause})")


def setup(command: str = "gen3jax") -> None:
    """Float64 on and the persistent compilation cache, which is optional: one warning line if it cannot be used."""
    import gen3jax
    from gen3jax.runtime.cache import enable_compilation_cache

    gen3jax.enable_float64()
    try:
        enable_compilation_cache()
    except OSError as err:
        print(f"{command}: warning: compile cache off ({one_line(err)}); compiling from scratch", file=sys.stderr)


def print_json(report: dict) -> None:
    """One JSON object on stdout (NaN and inf as null), nothing else."""
    from gen3jax.files import json_safe

    print(json.dumps(json_safe(report), allow_nan=False))


SKIP_CHECK_HELP = ("real arm: start without a passed `gen3jax check` (risky: an unchecked torque sign or an "
                   "undeclared tool makes the arm push against the hand or sag)")


def add_real_arm_options(parser, sim_rate_hz: float) -> None:
    """``--robot IP``, ``--kortex-mode`` (high_level, low_level_velocity) and ``--rate HZ`` of the measuring
    commands (calibrate, identify); ``sim_rate_hz``: the command's rate on the simulated arm [Hz], for the help."""
    parser.add_argument("--robot", metavar="IP", type=robot_address,
                        help="the real arm's address (default: the simulated arm)")
    parser.add_argument("--kortex-mode", choices=("high_level", "low_level_velocity"), default="high_level",
                        help="real arm: Kortex control path (default high_level)")
    parser.add_argument("--rate", type=RATE, metavar="HZ",
                        help=f"control rate [Hz] (default: {sim_rate_hz:g} on the simulated arm, the path's default "
                             "on the real one)")


def add_skip_check(parser) -> None:
    """The ``--skip-check`` flag of the commands that can drive a real arm."""
    parser.add_argument("--skip-check", action="store_true", help=SKIP_CHECK_HELP)


def require_bringup_check(args, *, compare_tool: bool = True) -> None:
    """Refuse a real-arm session (``--robot IP``) unless the arm's last ``gen3jax check`` passed and still holds
    (:func:`gen3jax.sessions.check.require_passed_check`: not stale, this gen3jax version, the tool of ``--tool`` /
    ``--payload-kg`` declared, unless ``compare_tool`` is False, then the arm's serial number and firmware, read
    from it, those of the check) (status 2), unless ``--skip-check``; nothing is moved before."""
    import functools

    from gen3jax.robot.kortex_session import KortexNotInstalledError
    from gen3jax.sessions.check_record import CheckRequiredError, read_arm_identity, require_passed_check

    tool = payload(args)
    try:
        require_passed_check(args.robot, override=args.skip_check, mode=args.kortex_mode,
                             payload_kg=(0.0 if tool is None else float(tool.mass)) if compare_tool else None,
                             payload_com_m=None if tool is None else tuple(tool.T_c),
                             device=functools.partial(read_arm_identity, args.robot))
    except CheckRequiredError as err:
        raise CommandError(str(err)) from None
    except KortexNotInstalledError as err:
        raise CommandError(str(err), EXIT_FAILURE) from None


# --- the tool on the flange and the compute backend: the options of every command that moves the arm ------------

PAYLOAD_MASS_MAX_KG = 20.0
"""Heaviest tool ``--payload-kg`` accepts [kg] (the range of a tool file too)."""
PAYLOAD_COM_MAX_M = 1.0
"""Farthest tool centre of mass from the flange ``--payload-com`` accepts [m] (as a tool file)."""
PAYLOAD_MASS = real(0.0, PAYLOAD_MASS_MAX_KG, unit="kg")
BACKENDS = ("auto", "native", "xla")
"""Compute backends of the controller step and the simulated arm: native C where it builds (``auto``), native
only (an error if it cannot build), or XLA."""


def add_payload_options(parser) -> None:
    """``--tool FILE.json`` or ``--payload-kg KG [--payload-com X Y Z]``: the tool the model carries.

    ``--tool`` and ``--payload-kg`` exclude each other (argparse's one-line error, status 2); read the model
    with :func:`payload_model`.
    """
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--tool", metavar="FILE.json",
                       help="the tool on the flange, a file of gen3jax identify (default: none); the model, and so "
                            "the controller's gravity and torque estimate, carry it")
    group.add_argument("--payload-kg", type=PAYLOAD_MASS, metavar="KG",
                       help=f"or: the tool's mass [kg], in [0, {PAYLOAD_MASS_MAX_KG:g}] (a point mass; default none)")
    parser.add_argument("--payload-com", type=finite, nargs=3, metavar=("X", "Y", "Z"),
                        help=f"with --payload-kg: the tool's centre of mass in the flange (tool) frame [m], within "
                             f"{PAYLOAD_COM_MAX_M:g} m of the flange (default 0 0 0)")


def payload(args):
    """The :class:`gen3jax.model.Payload` of :func:`add_payload_options`' flags, or None for none.

    Raises:
      CommandError: ``--payload-com`` without ``--payload-kg`` or beside ``--tool``, a centre of mass beyond
        :data:`PAYLOAD_COM_MAX_M`, an unreadable or invalid tool file or ``--calibration`` file (status 2).
    """
    from gen3jax.model import Payload

    calibration(args)  # a bad --calibration file too: one line, before anything is built
    tool, mass, com = getattr(args, "tool", None), getattr(args, "payload_kg", None), getattr(args, "payload_com", None)
    if com is not None and mass is None:
        raise CommandError("--payload-com needs --payload-kg (a tool file holds its own centre of mass)"
                           if tool is not None else "--payload-com needs --payload-kg")
    if tool is not None:
        from gen3jax.sessions.identify import load_tool

        try:
            return load_tool(tool)
        except (OSError, ValueError) as err:
            raise CommandError(f"--tool: {err}") from None
    if mass is None:
        return None
    com = (0.0, 0.0, 0.0) if com is None else tuple(float(x) for x in com)
    if math.hypot(*com) > PAYLOAD_COM_MAX_M:
        raise CommandError(f"--payload-com {' '.join(f'{x:g}' for x in com)}: the centre of mass must lie within "
                           f"{PAYLOAD_COM_MAX_M:g} m of the flange, got {math.hypot(*com):.3g} m")
    return Payload(float(mass), com)


def payload_model(args, **gen3_kwargs):
    """The arm (:func:`gen3jax.model.gen3`, more arguments in ``gen3_kwargs``) carrying the tool of
    ``--tool`` / ``--payload-kg`` / ``--payload-com`` (:func:`payload`); a bare arm without them.

    Call it after :func:`setup` (float64 on: the model's dtype follows it); :func:`payload` checks the flags
    without building anything, for a check before a run starts.

    Raises:
      CommandError: a bad flag combination, value or tool file (status 2), before anything is opened or moved.
    """
    from gen3jax.model import gen3

    model = gen3(payload=payload(args), **gen3_kwargs)
    cal = calibration(args)
    if cal is None:
        return model
    from gen3jax.calibration.file import calibrated_model

    return calibrated_model(model, cal)


# --- the calibrated twin: --calibration FILE on every command that uses the model or the simulated arm ----------


def add_calibration_option(parser) -> None:
    """``--calibration FILE.json``: a file of ``gen3jax calibrate``; :func:`payload_model` then returns the
    calibrated arm (the controller's gravity and torque estimate) and :func:`twin_options` the simulated arm's
    servo, friction, armature, sensor offsets and feedback latency."""
    parser.add_argument("--calibration", metavar="FILE.json",
                        help="a calibration file of gen3jax calibrate: the model (gravity, torque estimate) and the "
                             "simulated arm (servo, friction, armature, sensor offsets, latency) take it "
                             "(default: none, the URDF's arm)")


def calibration(args):
    """The :class:`gen3jax.calibration.file.Calibration` of ``--calibration`` (read once), or None without it.

    Raises:
      CommandError: an unreadable or invalid file, every bad field in the one line (status 2).
    """
    path = getattr(args, "calibration", None)
    if path is None:
        return None
    cached = getattr(args, "_calibration_read", None)
    if cached is not None and cached[0] == path:
        return cached[1]
    from gen3jax.calibration.file import read_calibration

    try:
        cal = read_calibration(path)
    except (OSError, ValueError) as err:
        raise CommandError("--calibration: " + "; ".join(str(err).splitlines())) from None
    args._calibration_read = (path, cal)
    return cal


def twin_options(args, model, **sim_options) -> dict:
    """``sim_options`` (arguments of :class:`gen3jax.robot.sim_arm.SimArm`) with the calibration of
    ``--calibration`` put in (:func:`gen3jax.robot.sim_arm.twin_options`; ``model``: the calibrated arm),
    unchanged without it."""
    cal = calibration(args)
    if cal is None:
        return sim_options
    from gen3jax.robot.sim_arm import twin_options as sim_twin

    return sim_twin(cal, model, **sim_options)


BACKEND_HELP = ("compute backend of the controller step and the simulated arm: native C code when a C compiler "
                "builds it, else XLA with a one-line note (auto, default), native only (an error if it cannot "
                "build), or xla")


def add_backend_option(parser, help: str = BACKEND_HELP) -> None:  # noqa: A002 (argparse's own name)
    """``--backend {auto,native,xla}`` (default auto): what computes the controller step and the simulated arm
    (``help``: the option's help text, for a command where it computes less)."""
    parser.add_argument("--backend", choices=BACKENDS, default="auto", help=help)


# --- the robot a command runs on -----------------------------------------------------------------------------


def robot_from_args(args, model, **sim_options):
    """The arm of a command's flags, not opened yet: the real one with ``--robot IP``, else the simulated one.

    Args:
      args: parsed flags; ``args.robot`` (the arm's address, None: the simulated arm) and, with it,
        ``args.kortex_mode`` (the Kortex control path).
      model: the arm the robot carries and enforces the limits of (:func:`payload_model`).
      sim_options: more arguments of :class:`gen3jax.robot.sim_arm.SimArm` (``hand``, ``seed``, ...); with
        ``--calibration`` the simulated arm is its twin (:func:`twin_options`).

    Returns:
      a :class:`gen3jax.robot.kortex.KortexArm` (``ip=args.robot``, ``mode=args.kortex_mode``), or a
      :class:`gen3jax.robot.sim_arm.SimArm`.

    Raises:
      CommandError: ``--robot`` given and Kinova's kortex_api does not import (one line with the install steps).
    """
    if args.robot is None:
        from gen3jax.robot.sim_arm import SimArm

        return SimArm(model, **twin_options(args, model, **sim_options))
    from gen3jax.robot import kortex
    from gen3jax.robot.kortex_session import import_kortex_api

    if getattr(kortex.KortexArm, "__module__", None) == kortex.__name__:  # the real client (a stand-in brings its own)
        try:  # now, in one line, not at the arm's open after the controller has compiled
            import_kortex_api()
        except ImportError as err:
            raise CommandError(f"--robot {args.robot}: {import_problem(err)}") from None
    return kortex.KortexArm(model, ip=args.robot, mode=args.kortex_mode)
