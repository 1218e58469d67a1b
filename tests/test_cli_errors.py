"""Every bad input a one-line error: the table of what a new user may type, one row per case.

Each row runs ``gen3jax.cli.main`` in-process and asserts the exit status (2: usage, 1: run time),
that stderr is exactly one line ``gen3jax CMD: ...`` holding the row's key phrase, that stdout is empty
(no traceback anywhere) and that no file changed: the test's folder, its parent (``demo --out DIR``
must not write ``DIR.png``) and the input files are snapshot before and after. Whatever would start a
run, open the arm, tune or benchmark raises AssertionError here (:func:`no_work`), so a check that comes
too late fails loudly and cheaply. The last tests check that the compile cache is optional and that
``teach`` never replaces a good file with a run that stopped early.
"""

import hashlib
import json
import pathlib
import subprocess
import sys
import types

import jax
import numpy as np
import pytest

import gen3jax.tuning.run  # noqa: F401  (imported here: MuJoCo's mjx prints two lines at its first import)
from gen3jax.cli import main
from gen3jax.control import teach, trajectory
from gen3jax.control.gains import save_gains
from gen3jax.control.joint import default_gains
from gen3jax.model import gen3, pose
from gen3jax.robot.kortex import KortexArm as REAL_KORTEX_ARM

MODEL = gen3()


def synthetic_recording(amp=0.3, T=3.0):
    """A 1 kHz recording: still, a raised-cosine move of every joint by ``amp`` [rad] over 1-2 s, still."""
    t = np.arange(int(T * 1000)) * 1e-3
    u = np.clip(t - 1.0, 0.0, 1.0)
    q = pose("home") + (0.5 - 0.5 * np.cos(np.pi * u))[:, None] * amp
    qd = (0.5 * np.pi * np.sin(np.pi * u))[:, None] * amp * np.ones(7)
    return teach.Recording(t, q, qd, np.zeros_like(q))


def write_teach(path, arrays, info, **changes):
    config = teach.ProcessConfig()
    return teach.save_teach(path, MODEL, {**arrays, **changes}, info, config, {"source": {"robot": "synthetic"}})


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """The input files of the table, by name (good ones too, for the cases where another flag is wrong)."""
    d = tmp_path_factory.mktemp("inputs")
    files = {}

    def text(name, content):
        (d / name).write_text(content)
        files[name] = str(d / name)

    save_gains(d / "gains_good.json", default_gains(MODEL))
    files["gains_good"] = str(d / "gains_good.json")
    good = json.loads((d / "gains_good.json").read_text())

    def gains(name, **fields):
        text(name, json.dumps({**good, "gains": {**good["gains"], **fields}}))

    text("gains_truncated", (d / "gains_good.json").read_text()[:150])
    text("gains_kind", json.dumps({**good, "kind": "pid"}))
    gains("gains_negative", damping=[-1.0] * 7)
    gains("gains_bool", damping=[True] * 7)
    gains("gains_nan", damping=[float("nan")] * 7)  # json writes NaN
    gains("gains_observer", observer_gain=[1e9] * 7)
    gains("gains_damping", damping=[1e-12] * 7)
    gains("gains_cutoff", cutoff_hz=[1e6] * 7)
    (d / "gains_binary").write_bytes(b"\xff\xfe\x00binary")
    files["gains_binary"] = str(d / "gains_binary")

    text("wp_badjson", "[[0, 1, 2")
    text("wp_shape", json.dumps([[0, 1, 2], [3, 4, 5]]))
    text("wp_nan", "[[0, 0, 0, 0, 0, 0, NaN], [0, 0, 0, 0, 0, 0, 0]]")
    text("wp_limits", json.dumps([[0, 3.0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0]]))
    text("wp_text", json.dumps([["a"] * 7, [0] * 7]))
    text("wp_one", json.dumps([[0] * 7]))

    text("tc_badjson", '{"lr": ')
    text("tc_lr_nan", '{"lr": NaN}')
    text("tc_batch0", json.dumps({"batch": 0}))
    text("tc_unknown", json.dumps({"n_trian": 4}))

    _, arrays, info = teach.process(MODEL, synthetic_recording(), trajectory.limits(MODEL))
    files["teach_good"] = str(write_teach(d / "good.npz", arrays, info))
    raw = (d / "good.npz").read_bytes()
    (d / "truncated.npz").write_bytes(raw[: len(raw) // 2])
    files["teach_truncated"] = str(d / "truncated.npz")
    files["teach_speeds"] = str(write_teach(d / "speeds.npz", arrays, info, qd=arrays["qd"] * 0.5))
    jump = arrays["q"].copy()
    jump[len(jump) // 2 :, 0] += 0.5  # joint 1 (continuous) jumps 0.5 rad in 10 ms
    files["teach_jump"] = str(write_teach(d / "jump.npz", arrays, info, q=jump))

    other = d / "other_run"
    other.mkdir()
    (other / "checkpoint.json").write_text(json.dumps({"config": {"n_train": 999}, "config_sha256": "0" * 64}))
    files["ckpt_other"] = str(other)
    (d / "folder").mkdir()
    files["folder"] = str(d / "folder")
    return files


# (command line, exit status, key phrase of the message). {tmp}: the test's own folder; other names: `inputs`.
ROWS = [
    # demo
    ("demo --duration nan", 2, "--duration: must be a number in (0, 600] s"),
    ("demo --duration 1e9", 2, "(0, 600] s, got '1e9'"),
    ("demo --duration -1", 2, "--duration"),
    ("demo --duration soon", 2, "--duration"),
    ("demo --seed -1", 2, "--seed: must be an integer in [0,"),
    ("demo --out {tmp}", 2, "is a folder; give a file name ending in .png"),
    ("demo --out {tmp}/figure.jpg", 2, "must be a .png file name"),
    ("demo --out {tmp}/missing/figure.png", 2, "does not exist"),
    ("demo --out {gains_good}/figure.png", 2, "is a file, not a folder"),
    ("demo --log {tmp}", 2, "is a folder; give a file name ending in .npz"),
    ("demo --log {tmp}/run.txt", 2, "must be a .npz file name"),
    ("demo --gains {tmp}/nonexistent.json", 2, "no such file"),
    ("demo --tool {tmp}/nonexistent.json", 2, "--tool: tool file"),
    ("drag --tool {gains_truncated}", 2, "--tool: tool file"),
    ("demo --mode pid", 2, "invalid choice: 'pid'"),
    ("demo --payload-kg -1", 2, "--payload-kg: must be a number in [0, 20] kg"),
    ("demo --payload-kg nan", 2, "--payload-kg: must be a number in [0, 20] kg"),
    ("demo --payload-kg 1 --payload-com 0 0 inf", 2, "--payload-com: must be a finite number"),
    ("demo --payload-kg 1 --payload-com 0 0", 2, "--payload-com: expected 3 arguments"),
    ("demo --payload-com 0 0 0.1", 2, "--payload-com needs --payload-kg"),
    ("demo --backend gpu", 2, "invalid choice: 'gpu'"),
    ("drag --tool {gains_good} --payload-kg 1", 2, "--payload-kg: not allowed with argument --tool"),
    ("drag --payload-kg 1 --payload-com 1.5 0 0", 2, "within 1 m of the flange"),
    ("drag --robot 192.0.2.1 --kortex-mode low_level_torque", 2, "--mode cartesian commands joint speeds"),
    ("track --payload-kg 25", 2, "--payload-kg: must be a number in [0, 20] kg"),
    ("track --tool {tmp}/missing.json", 2, "--tool: tool file"),
    ("track --backend cuda", 2, "invalid choice: 'cuda'"),
    ("teach --out {tmp}/motion.npz --payload-com 0 0 1", 2, "--payload-com needs --payload-kg"),
    ("teach --out {tmp}/motion.npz --mode pid", 2, "invalid choice: 'pid'"),
    ("teach --out {tmp}/motion.npz --robot 192.0.2.1 --kortex-mode low_level_torque", 2,
     "--mode cartesian commands joint speeds"),
    ("replay {teach_good} --tool {gains_truncated}", 2, "--tool: tool file"),
    ("replay {teach_good} --payload-kg 1 --payload-com 0 2 0", 2, "within 1 m of the flange"),
    ("check --robot 192.0.2.1 --payload-kg 1 --tool {gains_good}", 2, "--tool: not allowed with argument --payload-kg"),
    ("check --robot 192.0.2.1 --tool {tmp}/missing.json", 2, "--tool: tool file"),
    # drag
    ("drag --gains /nonexistent.json", 2, "gains file /nonexistent.json: no such file"),
    ("drag --gains {gains_truncated}", 2, "not JSON, truncated"),
    ("drag --gains {gains_kind}", 2, "unknown kind 'pid'"),
    ("drag --gains {gains_negative}", 2, "damping[0] must be > 0"),
    ("drag --gains {gains_bool}", 2, "not true/false"),
    ("drag --gains {gains_nan}", 2, "gains.damping[0]: NaN is not a JSON number"),
    ("drag --gains {gains_observer}", 2, "observer_gain[0] = 1e+09 is implausible: allowed [1, 1000) 1/s"),
    ("drag --gains {gains_damping}", 2, "damping[0] = 1e-12 is implausible: allowed [0.1, 1000] N m s/rad"),
    ("drag --gains {gains_cutoff}", 2, "cutoff_hz[0] = 1e+06 is implausible: allowed [0.1, 500) Hz"),
    ("drag --gains {folder}", 2, "is a folder, not a file"),
    ("drag --gains {gains_binary}", 2, "not a text file"),
    ("drag --mode paper --gains {gains_good}", 2, "holds AdmittanceGains, not gains for --mode paper"),
    ("drag --rate 1e-9", 2, "--rate: must be a number in [10, 1000] Hz"),
    ("drag --rate nan", 2, "--rate"),
    ("drag --rate 300", 2, "the simulated arm runs at 1000/n Hz"),
    ("drag --robot 192.0.2.1 --rate 200", 2, "high-level path runs at 10-100 Hz"),
    ("drag --robot 192.0.2.1 --kortex-mode low_level_velocity --rate 500", 2, "runs at 1000 Hz only"),
    ("drag --robot 192.0.2.1 --kortex-mode low_level_torque --mode paper", 2, "cannot run in --kortex-mode"),
    ("drag --robot 192.0.2.1 --log {tmp}/run.txt", 2, "must be a .npz file name"),
    ("drag --watchdog-periods 0", 2, "--watchdog-periods: must be a number in [1, 50]"),
    ("drag --watchdog-periods 51", 2, "[1, 50]"),
    ("drag --log {tmp}", 2, "is a folder"),
    ("drag --out {tmp}/missing/run.png", 2, "does not exist"),
    ("drag --hand-path wave", 2, "invalid choice: 'wave'"),
    # track
    ("track --push-direction 0 0 0", 2, "--push-direction 0 0 0: must be a non-zero vector"),
    ("track --push-direction nan 0 1", 2, "--push-direction: must be a finite number"),
    ("track --push-force nan", 2, "--push-force: must be a number in [0, 100] N"),
    ("track --push-force -5", 2, "--push-force"),
    ("track --push-at 100", 2, "--push-at 100: the run ends at"),
    ("track --waypoints {tmp}/missing.json", 2, "no such file"),
    ("track --waypoints {wp_badjson}", 2, "not JSON"),
    ("track --waypoints {wp_shape}", 2, "must have shape (N, 7)"),
    ("track --waypoints {wp_nan}", 2, "[0][6]: NaN is not a JSON number"),
    ("track --waypoints {wp_limits}", 2, "joint 2 = 3.0000 rad is outside its limits"),
    ("track --waypoints {wp_text}", 2, "list of 7-vectors of numbers"),
    ("track --waypoints {wp_one}", 2, "at least 2 points"),
    ("track --speed-fraction 0", 2, "--speed-fraction: must be a number in (0, 1]"),
    ("track --accel-fraction 1.5", 2, "--accel-fraction"),
    ("track --duration 1e9", 2, "--duration"),
    ("track --rate 500", 2, "--rate is for the real arm"),
    ("track --out {tmp}", 2, "is a folder"),
    ("track --log {tmp}/run.png", 2, "must be a .npz file name"),
    # teach
    ("teach --out {tmp}", 2, "is a folder; give a file name ending in .npz"),
    ("teach --out {tmp}/motion.txt", 2, "must be a .npz file name"),
    ("teach --out {tmp}/missing/motion.npz", 2, "does not exist"),
    ("teach --out {tmp}/motion.npz --duration 0", 2, "--duration"),
    ("teach --out {tmp}/motion.npz --hand-path none", 2, "invalid choice: 'none'"),
    ("teach", 2, "the following arguments are required: --out"),
    # replay
    ("replay {tmp}/missing.npz", 2, "no such file"),
    ("replay {folder}", 2, "is a folder, not a file"),
    ("replay {teach_truncated}", 2, "truncated or corrupt"),
    ("replay {teach_speeds}", 2, "contradicts the positions q"),
    ("replay {teach_jump}", 2, "jump between samples"),
    ("replay {teach_good} --speed 0", 2, "--speed: must be a number in (0, 4]"),
    ("replay {teach_good} --speed 10", 2, "--speed"),
    ("replay {teach_good} --speed nan", 2, "--speed"),
    ("replay {teach_good} --out {tmp}/replay.pdf", 2, "must be a .png file name"),
    # tune
    ("tune --iterations -1", 2, "--iterations: must be an integer in [1,"),
    ("tune --n-train 0", 2, "--n-train"),
    ("tune --n-val 0", 2, "--n-val"),
    ("tune --seed -1", 2, "--seed"),
    ("tune --config {tmp}/missing.json --out {tmp}/run", 2, "no such file"),
    ("tune --config {tc_badjson} --out {tmp}/run", 2, "JSON"),
    ("tune --config {tc_lr_nan} --out {tmp}/run", 2, "lr"),
    ("tune --config {tc_batch0} --out {tmp}/run", 2, "batch"),
    ("tune --config {tc_unknown} --out {tmp}/run", 2, "unknown field"),
    ("tune --out {gains_good}", 2, "is a file, not a folder"),
    ("tune --resume --out {tmp}/run", 2, "nothing to continue"),
    ("tune --validate-only --out {tmp}/run", 2, "gains_tuned.json not found"),
    ("tune --resume --validate-only --out {tmp}/run", 2, "exclude each other"),
    ("tune --curves-only --validate-only --out {tmp}/run", 2, "--validate-only and --curves-only exclude each other"),
    ("tune --curves-only --out {tmp}/run", 2, "results.json not found"),
    # a usage error found by the tuning run before it computes or writes anything (gen3jax.tuning.run.run)
    ("tune --resume --out {ckpt_other}", 2, "another tuning config"),
    # recover
    ("recover --n 0", 2, "--n: must be an integer in [1,"),
    ("recover --n -3", 2, "--n"),
    ("recover --eps nan", 2, "--eps: must be a number in (0, 1] m"),
    ("recover --eps 0", 2, "--eps"),
    ("recover --gains {gains_observer}", 2, "observer_gain[0]"),
    ("recover --gains {tmp}/missing.json", 2, "no such file"),
    ("recover --mode paper --gains {gains_good}", 2, "holds admittance gains"),
    ("recover --config {tmp}/missing.json", 2, "no such file"),
    ("recover --config {tc_badjson}", 2, "JSON"),
    ("recover --plots {gains_good}", 2, "is a file, not a folder"),
    ("recover --rollouts gpu", 2, "invalid choice: 'gpu'"),
    # verify
    ("verify --n 0", 2, "--n: must be an integer in [1,"),
    ("verify --n many", 2, "--n"),
    ("verify --energy-seconds inf", 2, "--energy-seconds: must be a number in (0, 60] s"),
    ("verify --variant v99", 2, "invalid choice: 'v99'"),
    # bench
    ("bench throughput --batch 0", 2, "--batch: must be an integer in [1,"),
    ("bench throughput --batch 1024 -5", 2, "--batch"),
    ("bench throughput --repeats 0", 2, "--repeats"),
    ("bench dynamics --n-calls -3", 2, "--n-calls"),
    ("bench dynamics --batch 0", 2, "--batch"),
    ("bench cycle --cycles 0", 2, "--cycles"),
    ("bench cycle --realtime-s -1", 2, "--realtime-s: must be a number in [0, 600] s"),
    ("bench scale --steps 0", 2, "--steps"),
    ("bench scale --divisor 0", 2, "--divisor"),
    ("bench scale --tune-batch -1", 2, "--tune-batch"),
    ("bench dispatch --rounds 0", 2, "--rounds"),
    ("bench dispatch --warmup -1", 2, "--warmup"),
    ("bench nothing", 2, "invalid choice: 'nothing'"),
    # no command
    ("bogus", 2, "invalid choice: 'bogus'"),
    ("", 2, "the following arguments are required: command"),
]


@pytest.fixture
def no_work(monkeypatch):
    """Starting a run, opening the arm, tuning, a study or a benchmark raises AssertionError."""
    import gen3jax.cli.bench_cycle
    import gen3jax.cli.bench_dispatch
    import gen3jax.cli.bench_dynamics
    import gen3jax.cli.bench_scale
    import gen3jax.cli.bench_throughput
    import gen3jax.robot.kortex
    import gen3jax.robot.sim_arm
    import gen3jax.runtime.loop
    import gen3jax.tuning.gradient
    import gen3jax.tuning.recovery
    import gen3jax.tuning.validate
    import gen3jax.verify.run

    def started(*args, **kwargs):
        raise AssertionError("a bad input got past the checks: the work started")

    for module, name in ((gen3jax.robot.sim_arm, "SimArm"), (gen3jax.robot.kortex, "KortexArm"),
                         (gen3jax.runtime.loop, "run_loop"), (gen3jax.tuning.gradient, "adam"),
                         (gen3jax.tuning.validate, "validate_run"), (gen3jax.tuning.recovery, "run_study"),
                         (gen3jax.verify.run, "run_verify"), (gen3jax.cli.bench_cycle, "run"),
                         (gen3jax.cli.bench_dispatch, "run"), (gen3jax.cli.bench_dynamics, "run"),
                         (gen3jax.cli.bench_scale, "run"), (gen3jax.cli.bench_throughput, "run")):
        monkeypatch.setattr(module, name, started)


def snapshot(*folders) -> dict:
    """Every file under ``folders`` with its size and SHA-1, and every name directly in their parents."""
    state = {}
    for folder in folders:
        folder = pathlib.Path(folder)
        state[f"{folder.parent}/*"] = sorted(p.name for p in folder.parent.iterdir())
        for p in sorted(folder.rglob("*")):
            state[str(p)] = hashlib.sha1(p.read_bytes()).hexdigest() if p.is_file() else "folder"
    return state


def expected_prefix(argv: list) -> str:
    if not argv or argv[0] not in ("demo", "drag", "track", "teach", "replay", "check", "tune", "recover", "verify",
                                   "bench", "identify"):
        return "gen3jax: "
    if argv[0] == "bench" and len(argv) > 1 and not argv[1].startswith("-") and argv[1] != "nothing":
        return f"gen3jax bench {argv[1]}: "
    return f"gen3jax {argv[0]}: "


@pytest.mark.parametrize("line, status, phrase", ROWS, ids=[row[0] or "(nothing)" for row in ROWS])
def test_bad_input_is_one_line_and_changes_nothing(line, status, phrase, inputs, tmp_path, monkeypatch, capsys,
                                                   no_work, jax_cache_kept):
    argv = [word.format(tmp=tmp_path, **inputs) for word in line.split()]
    run_and_check(argv, status, phrase, tmp_path, pathlib.Path(inputs["gains_good"]).parent, monkeypatch, capsys)


def run_and_check(argv, status, phrase, tmp_path, inputs_folder, monkeypatch, capsys, allowed_warning=None):
    """Run ``argv``: exit ``status``, stdout empty, stderr one line ``gen3jax CMD: ...`` holding ``phrase`` (and
    at most one more line starting with ``allowed_warning``), no traceback, no file changed, no hang (20 s)."""
    import signal

    cwd = tmp_path / "cwd"  # default outputs (runs/...) would land here
    cwd.mkdir(exist_ok=True)
    monkeypatch.chdir(cwd)
    folders = (tmp_path, inputs_folder)
    before = snapshot(*folders)

    def hung(*args):
        raise AssertionError(f"gen3jax {' '.join(argv)[:80]} hung")

    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(20)
    try:
        code = main(argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    out, err = capsys.readouterr()
    assert out == ""
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if not (allowed_warning and line.startswith(allowed_warning))]
    assert len(lines) == 1 and len(err.splitlines()) <= 1 + bool(allowed_warning), err
    assert lines[0].startswith(expected_prefix(argv)), lines[0]
    assert phrase in lines[0], lines[0]
    assert code == status, lines[0]
    assert snapshot(*folders) == before


def test_the_table_covers_every_command():
    commands = {row[0].split()[0] for row in ROWS if row[0]}
    assert {"demo", "drag", "track", "teach", "replay", "check", "tune", "recover", "verify", "bench"} <= commands
    assert len(ROWS) >= 60


def test_every_numeric_benchmark_flag_is_bounded():
    from gen3jax.cli import bench as bench_cli
    from gen3jax.cli.bench import BenchParser

    for name, module in bench_cli.available().items():
        parser = BenchParser(prog=f"gen3jax bench {name}")
        module.add_arguments(parser)
        assert parser.unbounded == [], f"bench {name}: add the flags to gen3jax.cli.bench.BOUNDS"


def test_help_is_plain_text(capsys):
    """``--help`` of every command reads as plain text: no RST roles or double back-quotes."""
    commands = [[], ["demo"], ["drag"], ["track"], ["teach"], ["replay"], ["tune"], ["recover"], ["verify"],
                ["bench"]] + [["bench", name] for name in ("dynamics", "cycle", "scale", "throughput", "dispatch")]
    for argv in commands:
        assert main([*argv, "--help"]) == 0
        text = capsys.readouterr().out
        assert text.startswith("usage: gen3jax")
        for markup in ("``", ":func:", ":mod:", ":class:", ":data:", ".. math"):
            assert markup not in text, (argv, markup)


def test_an_unwritable_folder_is_refused_before_the_run(tmp_path, monkeypatch, capsys, no_work):
    """A read-only folder (simulated: root may write anywhere, so the probe itself is made to fail)."""
    import gen3jax.cli.common

    def read_only(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(gen3jax.cli.common, "tempfile", types.SimpleNamespace(TemporaryFile=read_only))
    for argv in (["drag", "--log", str(tmp_path / "run.npz")], ["teach", "--out", str(tmp_path / "m.npz")],
                 ["tune", "--out", str(tmp_path / "run")], ["recover", "--plots", str(tmp_path)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"folder {tmp_path} is not writable (Permission denied)" in err
    assert list(tmp_path.iterdir()) == []


def test_output_folders_under_runs_are_created_later(tmp_path, monkeypatch):
    """The default outputs (runs/...) may name folders that do not exist yet; nothing is created by the check."""
    from gen3jax.cli.common import CommandError, output_file, output_folder

    monkeypatch.chdir(tmp_path)
    assert output_file("runs/demo/figure.png", "--out", ".png") == pathlib.Path("runs/demo/figure.png")
    assert output_folder("runs/tune", "--out") == pathlib.Path("runs/tune")
    with pytest.raises(CommandError, match="does not exist"):
        output_file("elsewhere/figure.png", "--out", ".png")
    assert list(tmp_path.iterdir()) == []


# --- the compile cache is optional ---------------------------------------------------------------------------


class ReachedTheRun(Exception):
    pass


@pytest.mark.parametrize("case", ["home is a file", "cache path is a file"])
def test_an_unusable_compile_cache_warns_once_and_the_run_goes_on(case, tmp_path, monkeypatch, capsys,
                                                                   jax_cache_kept):
    import gen3jax.cli.drag

    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    if case == "home is a file":  # as unusable as a read-only home (root ignores permissions)
        monkeypatch.delenv("GEN3JAX_CACHE_DIR", raising=False)
        monkeypatch.setenv("HOME", str(blocker))
    else:
        monkeypatch.setenv("GEN3JAX_CACHE_DIR", str(blocker))
    cache_dir = jax.config.values["jax_compilation_cache_dir"]

    def reached(*args, **kwargs):
        raise ReachedTheRun

    monkeypatch.setattr(gen3jax.cli.drag, "simulate_drag", reached)
    with pytest.raises(ReachedTheRun):
        main(["demo", "--json", "--out", str(tmp_path / "demo.png")])
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("gen3jax demo: warning: compile cache off")
    assert str(blocker) in lines[0]
    assert jax.config.values["jax_compilation_cache_dir"] == cache_dir  # left as it was


# --- teach: a run that stopped early never replaces the last good file ------------------------------------------


def fake_drag(stop_reason, recording):
    """A stand-in for ``simulate_drag``: a run log of ``recording`` that stopped for ``stop_reason``."""

    def simulate_drag(*args, **kwargs):
        arrays = {"t": recording.t, "q": recording.q, "qd": recording.qd, "tau": recording.tau}
        return types.SimpleNamespace(log=types.SimpleNamespace(arrays=arrays), stop_reason=stop_reason), {}

    return simulate_drag


@pytest.mark.parametrize("stop_reason", [None, "watchdog: cycle took 12 periods"])
def test_teach_writes_atomically_and_keeps_the_last_good_file(stop_reason, tmp_path, monkeypatch, capsys,
                                                              jax_cache_kept):
    import gen3jax.sessions.drag

    out = tmp_path / "motion.npz"
    out.write_bytes(b"the last good recording")
    monkeypatch.setattr(gen3jax.sessions.drag, "simulate_drag", fake_drag(stop_reason, synthetic_recording()))
    code = main(["teach", "--out", str(out), "--json"])
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    partial = tmp_path / "motion.partial.npz"
    if stop_reason is None:
        assert code == 0 and captured.err == "" and report["file"] == str(out)
        teach.load_teach(out, MODEL)  # replaced, whole and valid
        assert not partial.exists()
    else:
        assert code == 1 and report["file"] == str(partial) and report["stop_reason"] == stop_reason
        assert out.read_bytes() == b"the last good recording"
        teach.load_teach(partial, MODEL)
        lines = captured.err.splitlines()
        assert len(lines) == 1 and "stopped early" in lines[0] and "left as it was" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted({out.name, partial.name} if stop_reason
                                                                else {out.name})  # no temporary file left


def test_teach_of_a_recording_without_motion_writes_nothing(tmp_path, monkeypatch, capsys, jax_cache_kept):
    import gen3jax.sessions.drag

    still = synthetic_recording(amp=0.0)
    monkeypatch.setattr(gen3jax.sessions.drag, "simulate_drag", fake_drag(None, still))
    assert main(["teach", "--out", str(tmp_path / "motion.npz")]) == 1
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("gen3jax teach: nothing written") and "never moved" in lines[0]
    assert captured.out == "" and list(tmp_path.iterdir()) == []


# --- by family: every reader, every flag a family applies to ---------------------------------------------------

# The JSON readers: (command line with {f} for the file, a good document, the path to a number in it, what the
# field check says of `true` there).
GOOD_TOOL = {"format": "gen3jax.tool", "version": 1, "mass_kg": 0.5, "com_m": [0.0, 0.0, 0.05], "fit": {}, "meta": {}}
JSON_READERS = {
    "tool": ("demo --tool {f}", GOOD_TOOL, ["mass_kg"], "mass_kg must be a number in [0, 20] kg"),
    "gains": ("drag --gains {f}", None, ["gains", "damping"], "not true/false"),
    "tuning config": ("tune --config {f} --out {tmp}/run", {"lr": 0.01}, ["lr"], "lr"),
    "recovery config": ("recover --config {f}", {"scenarios": {"horizon_s": 1.5}}, ["scenarios", "horizon_s"],
                        "horizon_s"),
    "waypoints": ("track --waypoints {f}", [[0.0] * 7, [0.1] * 7], [1, 0], "list of 7-vectors of numbers"),
    "teach metadata": ("replay {f}", None, ["rate_hz"], "rate_hz must be a positive number"),
}
# (JSON text put at the number's place, the key phrase); "deep" and "oversize" replace the whole document.
JSON_EDGES = {
    "true": ("true", None),
    "NaN": ("NaN", "NaN is not a JSON number"),
    "-Infinity": ("-Infinity", "-Infinity is not a JSON number"),
    "401-digit integer": ("1" + "0" * 400, "does not fit a float exactly (|n| > 2^53)"),
    "2^60": (str(2**60), f"integer {2**60} does not fit a float exactly"),
    "1e400": ("1e400", "number 1e400 is beyond the range of a float"),
    "duplicate key": ('{"a": 1, "a": 2}', "duplicate key 'a'"),
    "deep": (None, "nested 100000 deep, deeper than the 64 levels allowed"),
    "oversize": (None, "larger than the"),
}


def _json_text(doc, where, literal: str) -> str:
    """``doc`` as JSON with the raw ``literal`` at the path ``where``."""
    doc = json.loads(json.dumps(doc))
    node = doc
    for key in where[:-1]:
        node = node[key]
    node[where[-1]] = "@@HERE@@"
    return json.dumps(doc).replace('"@@HERE@@"', literal)


def _teach_with_meta(src, dst, meta_text: str):
    with np.load(src) as data:
        content = {k: data[k] for k in data.files}
    content["meta_json"] = np.array(meta_text)
    np.savez(dst, **content)


@pytest.fixture(scope="module")
def json_family(inputs, tmp_path_factory):
    """{(reader, edge): path} of every reader's file with every edge value."""
    d = tmp_path_factory.mktemp("json_family")
    with np.load(inputs["teach_good"]) as data:
        teach_meta = json.loads(str(data["meta_json"]))
    goods = {"gains": json.loads(pathlib.Path(inputs["gains_good"]).read_text()), "teach metadata": teach_meta}
    files = {}
    for reader, (_, good, where, _) in JSON_READERS.items():
        good = goods.get(reader, good)
        for edge, (literal, _) in JSON_EDGES.items():
            if edge == "deep":
                text = "[" * 100_000 + "]" * 100_000
            elif edge == "oversize":  # past the cap by whitespace alone (a valid document otherwise)
                cap = 2**20 if reader == "teach metadata" else 16 * 2**20
                text = json.dumps(good) + " " * cap
            else:
                text = _json_text(good, where, literal)
            name = f"{reader.replace(' ', '_')}-{edge.replace(' ', '_')}"
            if reader == "teach metadata":
                _teach_with_meta(inputs["teach_good"], d / f"{name}.npz", text)
                files[reader, edge] = str(d / f"{name}.npz")
            else:
                (d / f"{name}.json").write_text(text)
                files[reader, edge] = str(d / f"{name}.json")
    return files


def test_true_is_no_version_number(tmp_path, inputs, monkeypatch, capsys, no_work):
    """``"version": true`` equals 1 in Python: the tool reader refuses it as the gains and teach readers do."""
    path = tmp_path / "tool.json"
    path.write_text(json.dumps({**GOOD_TOOL, "version": True}))
    run_and_check(["demo", "--tool", str(path)], 2, "not a gen3jax.tool file, version 1", tmp_path,
                  pathlib.Path(inputs["gains_good"]).parent, monkeypatch, capsys)


@pytest.mark.parametrize("edge", list(JSON_EDGES))
@pytest.mark.parametrize("reader", list(JSON_READERS))
def test_json_edge_values_in_every_reader(reader, edge, json_family, inputs, tmp_path, monkeypatch, capsys, no_work):
    line, _, _, true_phrase = JSON_READERS[reader]
    phrase = JSON_EDGES[edge][1] or true_phrase
    if edge == "oversize" and reader == "teach metadata":
        phrase = "metadata larger than the 1048576 characters allowed"
    argv = [w.format(f=json_family[reader, edge], tmp=tmp_path) for w in line.split()]
    run_and_check(argv, 2, phrase, tmp_path, pathlib.Path(inputs["gains_good"]).parent, monkeypatch, capsys)


# Files that are not regular files, for every flag that reads one.
FILE_FLAGS = {
    "--tool": "demo --tool {f}",
    "--gains": "drag --gains {f}",
    "tune --config": "tune --config {f} --out {tmp}/run",
    "recover --config": "recover --config {f}",
    "--waypoints": "track --waypoints {f}",
    "replay FILE": "replay {f}",
    "recover --gains": "recover --gains {f}",
    "check --tool": "check --robot 192.0.2.1 --tool {f}",
}


@pytest.mark.parametrize("kind", ["FIFO", "/dev/zero", "folder"])
@pytest.mark.parametrize("flag", list(FILE_FLAGS))
def test_an_input_that_is_no_regular_file_is_refused_at_once(flag, kind, inputs, tmp_path, monkeypatch, capsys,
                                                             no_work):
    """A FIFO nobody writes to would block an open for ever, /dev/zero a read: both refused by stat first."""
    import os

    if kind == "FIFO":
        path = tmp_path / "input.fifo"
        os.mkfifo(path)
    else:
        path = "/dev/zero" if kind == "/dev/zero" else inputs["folder"]
    phrase = {"FIFO": f"{path}: is a FIFO (named pipe), not a regular file", "/dev/zero": "/dev/zero: is a device",
              "folder": "is a folder, not a file"}[kind]
    argv = [w.format(f=path, tmp=tmp_path) for w in FILE_FLAGS[flag].split()]
    run_and_check(argv, 2, phrase, tmp_path, pathlib.Path(inputs["gains_good"]).parent, monkeypatch, capsys)


# --robot, for every command that takes it.
ROBOT_COMMANDS = {
    "drag": ["drag"], "track": ["track"], "teach": ["teach", "--out", "{tmp}/m.npz"], "replay": ["replay", "{teach}"],
    "identify": ["identify"], "check": ["check"], "bench cycle": ["bench", "cycle"],
}
ROBOT_VALUES = {
    "": "must be the arm's IPv4 address (e.g. 192.168.1.10) or host name, got ''",
    "999.999.1.1": "an IPv4 address has four numbers 0-255",
    "192.168.1": "an IPv4 address has four numbers 0-255",
    "1.2.3.4.5": "an IPv4 address has four numbers 0-255",
    "192.168.1.10:10000": "an address alone, without a port or brackets (IPv6 is not used by the Gen3; the ports "
                          "are Kortex's own",
    "[fe80::1]": "an address alone, without a port or brackets",
    "arm_01.local": "must be an IPv4 address or a host name of letters, digits, dots and inner hyphens",
    "arm-.local": "must be an IPv4 address or a host name of letters",
    "a b": "must be an IPv4 address or a host name of letters",
    "x" * 64 + ".local": "must be an IPv4 address or a host name of letters, digits, dots and inner hyphens "
                         "(labels of 1-63",
}


@pytest.mark.parametrize("value", list(ROBOT_VALUES), ids=lambda v: repr(v[:20]))
@pytest.mark.parametrize("command", list(ROBOT_COMMANDS))
def test_robot_addresses_are_checked_by_every_command(command, value, inputs, tmp_path, monkeypatch, capsys,
                                                      no_work):
    argv = [w.format(tmp=tmp_path, teach=inputs["teach_good"]) for w in ROBOT_COMMANDS[command]] + ["--robot", value]
    run_and_check(argv, 2, f"argument --robot: {ROBOT_VALUES[value]}", tmp_path,
                  pathlib.Path(inputs["gains_good"]).parent, monkeypatch, capsys)


@pytest.mark.parametrize("address", ["192.168.1.10", "0.0.0.0", "255.255.255.255", "gen3.lab", "arm-1", "ARM.local."])
def test_good_robot_addresses_pass(address):
    from gen3jax.cli.common import robot_address

    assert robot_address(address) == address


@pytest.mark.parametrize("command", ["drag", "track", "replay", "teach"])
def test_a_real_arm_without_kortex_api_is_one_line(command, inputs, tmp_path, monkeypatch, capsys, no_work):
    """``--robot X --skip-check`` where kortex_api does not import: one line naming the install steps, before the
    controller compiles (the bring-up warning ``--skip-check`` asks for is the only other line)."""
    import sys

    import gen3jax.cli.common
    import gen3jax.robot.kortex

    monkeypatch.setitem(sys.modules, "kortex_api", None)  # `import kortex_api` raises ImportError
    monkeypatch.setattr(gen3jax.robot.kortex, "KortexArm", REAL_KORTEX_ARM)  # the real one: it needs the client
    monkeypatch.setattr(gen3jax.cli.common, "setup", lambda *a: None)  # no compile cache switched on here
    monkeypatch.setattr(gen3jax.cli.common, "payload_model", lambda args: MODEL)
    argv = [w.format(tmp=tmp_path, teach=inputs["teach_good"]) for w in ROBOT_COMMANDS[command]]
    argv += ["--robot", "192.0.2.1", "--skip-check"]
    for module in ("drag", "track"):
        monkeypatch.setattr(f"gen3jax.cli.{module}.setup", lambda *a: None, raising=False)
        monkeypatch.setattr(f"gen3jax.cli.{module}.payload_model", lambda args: MODEL, raising=False)
    monkeypatch.setattr("gen3jax.cli.drag._gains", lambda *a, **k: None)
    run_and_check(argv, 2, "--robot 192.0.2.1: Kinova's kortex_api does not import (", tmp_path,
                  pathlib.Path(inputs["gains_good"]).parent, monkeypatch, capsys,
                  allowed_warning="bring-up check skipped")


# Output names the file system would refuse at save time, for every flag that writes one.
OUTPUT_FLAGS = {
    "demo --out": ("demo --out {p}", ".png"), "demo --log": ("demo --log {p}", ".npz"),
    "drag --log": ("drag --log {p}", ".npz"), "track --out": ("track --out {p}", ".png"),
    "track --log": ("track --log {p}", ".npz"), "teach --out": ("teach --out {p}", ".npz"),
    "replay --log": ("replay {teach} --log {p}", ".npz"), "identify --out": ("identify --out {p}", ".json"),
    "tune --out": ("tune --out {p}", ""), "recover --plots": ("recover --plots {p}", ""),
}
OUTPUT_NAMES = {
    "a 300-byte name": (lambda tmp, sfx: f"{tmp}/{'n' * (300 - len(sfx))}{sfx}", "longer than the 255 this"),
    "fits, but not as .partial": (lambda tmp, sfx: f"{tmp}/{'n' * (250 - len(sfx))}{sfx}",
                                  "with the 8 bytes of .partial"),
    "a 300-byte folder": (lambda tmp, sfx: f"{tmp}/{'d' * 300}/run{sfx}", "is 300 bytes"),
    "a path over PATH_MAX": (lambda tmp, sfx: f"{tmp}/" + "/".join(["d" * 200] * 21) + f"/run{sfx}",
                             "the path is"),
}


@pytest.mark.parametrize("name", list(OUTPUT_NAMES))
@pytest.mark.parametrize("flag", list(OUTPUT_FLAGS))
def test_output_names_are_checked_before_the_run(flag, name, inputs, tmp_path, monkeypatch, capsys, no_work):
    line, suffix = OUTPUT_FLAGS[flag]
    make, phrase = OUTPUT_NAMES[name]
    if name == "fits, but not as .partial" and not suffix:
        pytest.skip("a folder has no .partial form (its check keeps room for the files inside)")
    path = make(tmp_path, suffix)
    argv = [w.format(p=path, teach=inputs["teach_good"]) for w in line.split()]
    run_and_check(argv, 2, phrase, tmp_path, pathlib.Path(inputs["gains_good"]).parent, monkeypatch, capsys)


def test_a_long_name_that_fits_is_written_whole(tmp_path):
    """The longest name the check lets through (NAME_MAX with its .partial) is written atomically: the temporary
    name is shortened to fit, never refused at save time."""
    from gen3jax.cli.common import check_name_length
    from gen3jax.files import write_text_atomic

    path = tmp_path / ("n" * (255 - 8 - 5) + ".json")
    check_name_length(path, "--out")
    write_text_atomic(path, "{}")
    write_text_atomic(path.with_name(path.stem + ".partial.json"), "{}")
    assert path.read_text() == "{}" and len(list(tmp_path.iterdir())) == 2


# Teach files that pass a trusting reader and crash (or exhaust) the replay.
def _npy_header(shape, descr="<f8") -> bytes:
    text = f"{{'descr': '{descr}', 'fortran_order': False, 'shape': {tuple(shape)!r}, }}".encode()
    text += b" " * (63 - (10 + len(text)) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text


@pytest.fixture(scope="module")
def teach_family(inputs, tmp_path_factory):
    import zipfile

    d = tmp_path_factory.mktemp("teach_family")
    src = inputs["teach_good"]
    with np.load(src) as data:
        content = {k: data[k] for k in data.files}

    def rewrite(name, **arrays):
        np.savez(d / name, **{**content, **arrays})
        return str(d / name)

    def with_member(name, member, blob):
        with zipfile.ZipFile(src) as zin, zipfile.ZipFile(d / name, "w") as zout:
            for info in zin.infolist():
                if info.filename != member:
                    zout.writestr(info, zin.read(info))
            zout.writestr(member, blob)
        return str(d / name)

    np.save(d / "plain.npy", content["q"])
    scale = 20000.0 / content["t"][-1]
    return {
        "float128": (rewrite("f128.npz", q=content["q"].astype(np.longdouble)), "got float128"),
        "complex": (rewrite("c.npz", tau=content["q"].astype(complex)), "unexpected member(s) ['tau.npy']"),
        "object": (with_member("o.npz", "q.npy", _npy_header((len(content["t"]), 7), "|O")), "got object"),
        "plain .npy": (str(d / "plain.npy"), "a plain .npy array, not a teach file"),
        "extra 8 TB member": (with_member("x.npz", "huge.npy", _npy_header((142_857_142_857, 7))),
                              "unexpected member(s) ['huge.npy']"),
        "a header claiming 8 TB": (with_member("h.npz", "qdd.npy", _npy_header((142_857_142_857, 7))),
                                   "got (142857142857, 7)"),
        "20 000 s": (rewrite("long.npz", t=content["t"] * scale, rec_t=content["rec_t"] * scale),
                     "lasts 20000 s, longer than the 600 s a replay may take"),
    }


@pytest.mark.parametrize("case", ["float128", "complex", "object", "plain .npy", "extra 8 TB member",
                                  "a header claiming 8 TB", "20 000 s"])
def test_hostile_teach_files_are_refused_before_the_replay(case, teach_family, inputs, tmp_path, monkeypatch,
                                                           capsys, no_work):
    path, phrase = teach_family[case]
    run_and_check(["replay", path], 2, f"teach file {path}: ", tmp_path, pathlib.Path(inputs["gains_good"]).parent,
                  monkeypatch, capsys)
    run_and_check(["replay", path], 2, phrase, tmp_path, pathlib.Path(inputs["gains_good"]).parent, monkeypatch,
                  capsys)


def test_a_replay_too_slow_to_finish_is_refused_before_it_is_planned(inputs, tmp_path, monkeypatch, capsys,
                                                                     no_work):
    """``--speed 1e-9`` would stretch a 2 s file to 63 years (31 TiB of plan at 1 kHz)."""
    run_and_check(["replay", inputs["teach_good"], "--speed", "1e-9"], 2,
                  "speed 1e-09: the replay would take", tmp_path, pathlib.Path(inputs["gains_good"]).parent,
                  monkeypatch, capsys)


def test_python_m_gen3jax_cli_is_the_command():
    """``python -m gen3jax.cli`` (no script on the path) parses as ``gen3jax`` does: a bad command, one line, 2."""
    done = subprocess.run([sys.executable, "-m", "gen3jax.cli", "fly"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gen3jax: ") and "'fly'" in lines[0], done.stderr
