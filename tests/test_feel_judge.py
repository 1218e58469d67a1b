"""The judge of a tuned gains file (issue 24 item 3): bench feel with the file against bench feel with the defaults.

The rules (:func:`gen3jax.bench.feel_judge.compare`) on hand-made target lists with the bench's own target names
(no target lost, none worse by more than 5 %, a peak-force or let-go figure better); which targets are peak and
let-go figures; the recommended file; the wiring of :func:`judge` (the same bench twice, only the gains differ);
and, slow, the real bench judging a file that holds the defaults (identical figures: ratios 1, nothing better).
"""

import json

import pytest

from gen3jax.bench import feel, feel_judge
from gen3jax.cli import main
from gen3jax.control.cartesian import default_cartesian_gains
from gen3jax.control.gains import load_gains, save_gains
from gen3jax.model import gen3

RATES = (1000.0, 40.0)


def bench_targets(values: dict | None = None) -> list:
    """bench feel's targets (their names from :func:`gen3jax.bench.feel.targets`), each with a value half its
    target (1 for a count target of 0) and passed, or ``values[index]`` (value, passed)."""
    out = []
    for i, t in enumerate(feel.targets([], RATES)):
        v = 0.5 * t["target"] if t["target"] > 0 else 1.0
        v, ok = (values or {}).get(i, (v, v <= t["target"]))
        out.append(dict(t, value=v, passed=ok))
    return out


def index(prefix: str) -> int:
    return next(i for i, t in enumerate(feel.targets([], RATES)) if t["name"].startswith(prefix))


PEAK = index("peak force,")
RIPPLE = index("reversals, jerks, 0.5 m/s, hands to 5000 N/m: ripple")
LET_GO = index("tool motion after let-go, 5 s, start >= 3 deg")
VIOLATIONS = index("pull into a limit: limit violations")


def test_peak_and_let_go_figures_are_the_bench_targets_of_those_names():
    """Every bench feel target is classified by its name: the 1 kHz peak and each slower rate's peak / bound
    are peak figures, the three motions after a let-go let-go figures, nothing else either."""
    kinds = {t["name"]: feel_judge.compare([t], [t])["rows"][0]["kind"] for t in bench_targets()}
    peak = [n for n, k in kinds.items() if k == "peak"]
    let_go = [n for n, k in kinds.items() if k == "let_go"]
    assert len(peak) == 2 and peak[0].startswith("peak force, 20 cm in 1 s") and "40 Hz: peak / the printed" in peak[1]
    assert sorted(let_go) == sorted(n for n in kinds if "motion after let-go" in n) and len(let_go) == 3, let_go
    assert all(kinds[n] is None for n in kinds if n not in peak + let_go)


def test_the_figure_of_merit_rules():
    d = bench_targets()
    same = feel_judge.compare(d, bench_targets())
    assert not same["holds"] and same["failed"] == ["neither a peak-force nor a let-go figure is better than the "
                                                     "defaults'"]
    assert all(r["ratio"] == 1.0 and r["verdict"] == "same" for r in same["rows"])

    lighter = feel_judge.compare(d, bench_targets({PEAK: (0.9 * d[PEAK]["value"], True)}))
    assert lighter["holds"] and lighter["failed"] == [] and lighter["better"] == [d[PEAK]["name"]]
    assert lighter["rows"][PEAK]["ratio"] == pytest.approx(0.9) and lighter["rows"][PEAK]["verdict"] == "better"

    # 4 % worse ripple is within the 5 %; 6 % is not, and the line names the figure and the ratio
    r = d[RIPPLE]["value"]
    ok = feel_judge.compare(d, bench_targets({PEAK: (7.0, True), RIPPLE: (1.04 * r, True)}))
    assert ok["holds"], ok["failed"]
    bad = feel_judge.compare(d, bench_targets({PEAK: (7.0, True), RIPPLE: (1.06 * r, True)}))
    assert not bad["holds"] and len(bad["failed"]) == 1
    assert bad["failed"][0].startswith("worse by more than 5 %: reversals") and "x1.06" in bad["failed"][0]
    assert bad["rows"][RIPPLE]["verdict"] == "worse"

    # a target lost within 5 % (0.99 -> 1.01 mm of a 1 mm target) fails on its own; the let-go got worse, so the
    # better peak is what is better
    lost = feel_judge.compare(bench_targets({LET_GO: (0.99e-3, True)}),
                              bench_targets({LET_GO: (1.01e-3, False), PEAK: (7.0, True)}))
    assert not lost["holds"] and len(lost["failed"]) == 1 and lost["failed"][0].startswith("target lost: tool motion")
    assert lost["rows"][LET_GO]["verdict"] == "lost" and lost["better"] == [d[PEAK]["name"]]

    # a count from 0 up is infinitely worse; a figure only one bench measured is listed, not judged
    count = feel_judge.compare(bench_targets({VIOLATIONS: (0, True)}),
                               bench_targets({VIOLATIONS: (2, False), PEAK: (7.0, True), RIPPLE: (None, None)}))
    assert count["rows"][VIOLATIONS]["ratio"] == float("inf") and count["rows"][RIPPLE]["verdict"] == "n/a"
    assert [f.split(":")[0] for f in count["failed"]] == ["target lost", "worse by more than 5 %"]
    with pytest.raises(ValueError, match="different targets"):
        feel_judge.compare(d, d[1:])


def test_recommend_writes_the_tuned_file_only_if_the_verdict_holds(tmp_path):
    model = gen3()
    defaults = default_cartesian_gains(model, 1e-3)
    tuned = defaults._replace(damping=0.8 * defaults.damping)
    save_gains(tmp_path / "tuned.json", tuned, meta=dict(control_rates_hz=[1000.0], source="test"))
    held = dict(feel_judge.compare(bench_targets(), bench_targets({PEAK: (6.0, True)})),
                gains=str(tmp_path / "tuned.json"))
    feel_judge.recommend(held, tmp_path / "rec.json", model)
    g, meta = load_gains(tmp_path / "rec.json")
    assert float(g.damping[0]) == pytest.approx(0.8 * float(defaults.damping[0]), rel=1e-12)
    assert meta["recommended"].startswith("bench feel on the twin: no target lost") and meta["source"] == "test"
    failed = dict(feel_judge.compare(bench_targets(), bench_targets()), gains=str(tmp_path / "tuned.json"))
    feel_judge.recommend(failed, tmp_path / "rec.json", model)
    g, meta = load_gains(tmp_path / "rec.json")
    assert float(g.damping[0]) == pytest.approx(float(defaults.damping[0]), rel=1e-12)
    assert meta["control_rates_hz"] == [1000.0] and "failed bench feel's figure of merit" in meta["recommended"]


def test_judge_runs_the_same_bench_twice_and_only_the_gains_differ(tmp_path, monkeypatch):
    """:func:`judge` calls the bench with the defaults (no file) and with the file, every other argument the same,
    and compares their targets (the bench itself replaced by a record of its calls)."""
    calls = []

    def fake_collect(mode, quick, path, seed, progress, n, calibration):
        calls.append((mode, quick, path, seed, n, calibration))
        value = 5.0 if path is None else 4.0
        t = bench_targets({PEAK: (value, True)})
        rows = [{"rate_hz": 1000.0, "peak_force_N": value, "release_motion_m": 1e-4, "stop_reason": None},
                {"rate_hz": 40.0, "peak_force_N": 20.0, "release_motion_m": 3e-4, "stop_reason": None}]
        return {"targets": t, "rows": rows, "wall_s": 1.0,
                **({"gains": {"note": "at 1000 Hz", "file_at_hz": [1000.0]}} if path else {})}

    path = tmp_path / "g.json"
    save_gains(path, default_cartesian_gains(gen3(), 1e-3))
    monkeypatch.setattr(feel_judge, "collect", fake_collect)
    j = feel_judge.judge(path, None, quick=True, n=3, seed=5)
    assert calls == [("cartesian", True, None, 5, 3, None), ("cartesian", True, path, 5, 3, None)]
    assert j["holds"] and j["rows"][PEAK]["ratio"] == pytest.approx(0.8) and j["gains_note"] == "at 1000 Hz"
    by_name = {r["name"]: r for r in j["rows"]}
    peak = by_name["at the file's rates: peak force while gripped, worst row [N]"]
    assert (peak["defaults"], peak["tuned"], peak["kind"]) == (5.0, 4.0, "peak")  # the 40 Hz row's 20 N left out
    assert j["targets_only"] == {"holds": True, "failed": []}
    text = feel_judge.format_judgement(j)
    assert "figure of merit holds" in text and "0.8 " in text.split("\n")[2 + PEAK + 1]
    assert "(the bench's targets alone: hold)" in text


def test_rate_figures_take_the_worst_row_at_the_file_rates():
    rows = [dict(rate_hz=1000.0, peak_force_N=12.0, release_motion_m=4e-4, ripple_N=0.5, growth=0.9, stop_reason=None,
                 limit_violations=2),
            dict(rate_hz=1000.0, peak_force_N=30.0, release_motion_m=1e-4, ripple_N=None, growth=float("nan"),
                 stop_reason="implausible feedback", limit_violations=1),
            dict(rate_hz=1000.0, peak_force_N=None, stop_reason="torque sensor fault", limit_violations=0),
            dict(rate_hz=10.0, peak_force_N=90.0, release_motion_m=3e-3, ripple_N=6.0, growth=1.2, stop_reason="x",
                 limit_violations=5)]
    got = {f["name"].removeprefix("at the file's rates: ").split(",")[0]: f["value"]
           for f in feel_judge.rate_figures(rows, [1000.0])}
    assert got == {"peak force while gripped": 30.0, "tool motion after let-go": 4e-4, "ripple once held": 0.5,
                   "growth over the hold": 0.9, "stops of rows a hand guides [rows]": 1.0,
                   "limit violations [samples]": 3.0}
    assert all(f["value"] is None for f in feel_judge.rate_figures(rows, [20.0]))


def test_against_defaults_needs_a_gains_file(capsys):
    assert main(["bench", "feel", "--against-defaults"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--against-defaults judges a --gains FILE" in err[0], err


@pytest.mark.slow
def test_a_file_of_the_defaults_is_judged_the_same(tmp_path, capsys):
    """The real bench (quick matrix, no draws): a file holding the 1 kHz defaults gives every figure the defaults
    give (the bench is seeded: ratios exactly 1), so nothing is better and the defaults stay recommended."""
    path = tmp_path / "defaults.json"
    save_gains(path, default_cartesian_gains(gen3(), 1e-3), meta=dict(control_rates_hz=[1000.0]))
    assert main(["bench", "feel", "--quick", "--n", "0", "--gains", str(path), "--against-defaults", "--json",
                 "--strict"]) == 1
    j = json.loads(capsys.readouterr().out)
    measured = [r for r in j["rows"] if r["ratio"] is not None]
    assert len(measured) >= 8 and all(r["ratio"] == 1.0 for r in measured), measured
    assert not j["holds"] and j["failed"] == ["neither a peak-force nor a let-go figure is better than the defaults'"]


def test_tune_judge_flags_exclude_each_other(tmp_path, capsys):
    assert main(["tune", "--judge", "--no-judge", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--judge and --no-judge exclude each other" in err[0], err
    assert not (tmp_path / "run").exists()
