"""Every script of experiments/ at its ``--quick`` size, in this process (``main([...])``): the files it
writes and the figures it prints and saves (finite where they must be, the keys the README's tables use)."""

import importlib.util
import json
import math
import pathlib

import jax
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
TUNING_RUN = ROOT / "results" / "tuning" / "cartesian_cpu"
"""A committed tuning run (12 held-out scenarios, results.json and its gains files): tuning_tail reads only files."""


def script(name: str):
    """experiments/<name>.py as a module (the folder is not a package)."""
    spec = importlib.util.spec_from_file_location(f"experiments_{name}", ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(autouse=True)
def suite_cache(monkeypatch):
    """The scripts' compilation cache is the suite's (conftest.py), not the user's."""
    monkeypatch.setenv("GEN3JAX_CACHE_DIR", jax.config.jax_compilation_cache_dir)
    monkeypatch.setenv("MPLBACKEND", "Agg")


def finite(*values) -> bool:
    return all(isinstance(v, int | float) and math.isfinite(v) for v in values)


@pytest.mark.slow
def test_drag_and_drop(tmp_path, capsys):
    module = script("drag_and_drop")
    assert module.main(["--quick", "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "quick:" in text
    report = json.loads((tmp_path / "drag_and_drop.json").read_text())
    assert list(report) == ["cartesian", "admittance", "paper"]  # every law, the default first
    for mode, figures in report.items():
        assert (tmp_path / f"drag_and_drop_{mode}.png").stat().st_size > 0
        assert f"{mode}: effort_Ns" in text
        assert finite(figures["effort_Ns"], figures["peak_force_N"], figures["placement_error_m"])
    # the admittance laws hold the tool where it was dropped, within 1 cm of the drop point, still
    for mode in ("cartesian", "admittance"):
        assert report[mode]["stop_reason"] is None
        assert report[mode]["placement_error_m"] < 0.01
        assert report[mode]["moved_after_drop_m"] < 1e-4
        assert report[mode]["dragged_m"] > 0.15  # of the 20 cm dragged


@pytest.mark.slow
def test_recovery_study(tmp_path, capsys):
    module = script("recovery_study")
    gains = TUNING_RUN / "gains_tuned.json"  # Cartesian gains: run under the Cartesian law, by their kind
    assert module.main(["--quick", "--rollouts", "cpu", "--gains", str(gains), "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "2 scenarios of 1 s" in text and "(quick)" in text
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert list(summary) == ["cartesian", "admittance", "paper", "tuned"]
    assert summary["tuned"]["mode"] == "cartesian"
    for name, row in summary.items():
        assert row["mode"] == (name if name != "tuned" else "cartesian")
        assert 0.0 <= row["success_rate"] <= 1.0
        assert list((tmp_path / name).glob("*.png")), f"no plots for {name}"


def test_recovery_study_bad_gains(tmp_path, capsys):
    module = script("recovery_study")
    with pytest.raises(SystemExit) as stop:
        module.main(["--quick", "--gains", str(tmp_path / "none.json"), "--out", str(tmp_path)])
    assert stop.value.code == 2
    assert "--gains" in capsys.readouterr().err


@pytest.mark.slow
def test_guide_and_repeat(tmp_path, capsys):
    module = script("guide_and_repeat")
    assert module.main(["--quick", "--out", str(tmp_path)]) == 0
    assert "quick:" in capsys.readouterr().out
    report = json.loads((tmp_path / "guide_and_repeat.json").read_text())
    assert set(report) == {"teach", "replay_1x", "replay_pushed"}
    assert (tmp_path / "guide.npz").is_file()
    assert report["teach"]["samples"] > 10 and finite(report["teach"]["drag_tracking_rms_m"])
    for name in ("guide_and_repeat_replay.png", "guide_and_repeat_paths.png", "guide_and_repeat_pushed.png"):
        assert (tmp_path / name).stat().st_size > 0
    for key in ("replay_1x", "replay_pushed"):
        rep = report[key]
        assert rep["finished"] and rep["limit_violations"] == 0
        assert finite(rep["replay_rms_rad"], rep["tool_path_rms_m"])
        assert rep["tool_path_rms_m"] < 0.01  # the replay follows the recorded tool path within 1 cm
    assert report["replay_1x"]["detections"] == 0
    assert report["replay_pushed"]["detections"] >= 1  # the push is seen


@pytest.mark.slow
def test_interrupting(tmp_path, capsys):
    module = script("interrupting")
    assert module.main(["--quick", "--out", str(tmp_path)]) == 0
    assert "quick:" in capsys.readouterr().out
    report = json.loads((tmp_path / "interrupting.json").read_text())
    size = module.QUICK
    assert len(report["quiet"]) == len(module.SIGNALS) * len(size.quiet_motions)
    assert all(row["false_positives"] == 0 for row in report["quiet"].values())
    assert len(report["pushes"]) == len(module.SIGNALS) * len(size.push_motions) * len(size.forces)
    for row in report["pushes"]:
        assert row["finished"] and row["limit_violations"] == 0
        assert finite(row["detect_latency_ms"], row["peak_force_N"], row["max_deviation_m"])  # 20 N: detected
    assert list(report["demo"]) == list(size.targets)
    for target in size.targets:
        assert (tmp_path / f"interrupting_{target}.png").stat().st_size > 0
        assert report["demo"][target]["detections"] == 2  # both pushes


def test_tuning_tail(tmp_path, capsys):
    """The table by pull speed from the committed run's files (the rollouts of the bands take MJX compiles of
    minutes on this CPU: ``--quick`` is not run here)."""
    module = script("tuning_tail")
    assert module.main([str(TUNING_RUN), "--speeds-only", "--out", str(tmp_path)]) == 0
    assert "by pull speed" in capsys.readouterr().out
    speeds = json.loads((tmp_path / "speeds.json").read_text())
    recorded = json.loads((TUNING_RUN / "results.json").read_text())["validation_per_scenario"]
    rows = speeds["by_speed"]
    assert sum(row["n"] for row in rows) == len(recorded["defaults"])  # every held-out scenario in one band
    assert sum(row["share"] for row in rows) == pytest.approx(1.0)
    for row in rows:
        assert set(row["mean"]) == set(recorded) and finite(*row["mean"].values())


def test_tuning_tail_bad_run(tmp_path, capsys):
    module = script("tuning_tail")
    with pytest.raises(SystemExit) as stop:
        module.main([str(tmp_path), "--speeds-only", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2
    assert "results.json: no such file" in capsys.readouterr().err
