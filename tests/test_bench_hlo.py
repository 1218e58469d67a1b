"""Top-level op counting (bench/hlo.py) on tiny functions of known structure, and the timing helpers."""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax.bench import hlo, timing

# A hand-written module in the shape of jax 0.6's compiled text: a reduction region and a fused
# computation (whose instructions must not be counted), then the ENTRY computation with free ops
# (parameter, constant, get-tuple-element, tuple, bitcast), a tuple-typed custom call and a fusion.
HLO_TEXT = """HloModule jit_f, is_scheduled=true, entry_computation_layout={(f64[7]{0})->(f64[7]{0}, f64[])}

%region_0.1 (a: f64[], b: f64[]) -> f64[] {
  %a = f64[] parameter(0)
  %b = f64[] parameter(1)
  ROOT %add.1 = f64[] add(%a, %b)
}

%fused_computation (param_0: f64[7]) -> f64[7] {
  %param_0 = f64[7]{0} parameter(0)
  %sine.0 = f64[7]{0} sine(%param_0)
  ROOT %multiply.0 = f64[7]{0} multiply(%sine.0, %sine.0)
}

ENTRY %main.9 (Arg_0.1: f64[7]) -> (f64[7], f64[]) {
  %Arg_0.1 = f64[7]{0} parameter(0), metadata={op_name="x"}
  %constant.2 = f64[] constant(0)
  %custom-call.3 = (f64[7]{0}, s32[]) custom-call(%Arg_0.1), custom_call_target="lapack_dpotrf_ffi"
  %get-tuple-element.4 = f64[7]{0} get-tuple-element(%custom-call.3), index=0
  %bitcast.5 = f64[1,7]{1,0} bitcast(%get-tuple-element.4)
  %sine_multiply_fusion = f64[7]{0} fusion(%get-tuple-element.4), kind=kLoop, calls=%fused_computation
  %reduce.6 = f64[] reduce(%Arg_0.1, %constant.2), dimensions={0}, to_apply=%region_0.1
  ROOT %tuple.7 = (f64[7]{0}, f64[]) tuple(%sine_multiply_fusion, %reduce.6)
}
"""


def test_parser_counts_entry_ops_only():
    ops = [op for op, _ in hlo.entry_instructions(HLO_TEXT)]
    assert ops == ["parameter", "constant", "custom-call", "get-tuple-element", "bitcast", "fusion", "reduce", "tuple"]
    counts = hlo.op_breakdown_from_text(HLO_TEXT)
    assert counts == {"custom-call:lapack_dpotrf_ffi": 1, "fusion:kLoop": 1, "reduce": 1}


def test_parser_rejects_text_without_entry():
    with pytest.raises(ValueError, match="ENTRY"):
        hlo.entry_instructions(HLO_TEXT.split("ENTRY")[0])


def test_elementwise_chain_is_one_fusion():
    x = jnp.ones((3, 3))
    assert hlo.op_breakdown(lambda x: jnp.sin(x) * 2.0 + 1.0, x) == {"fusion:kLoop": 1}


def test_dots_are_counted_one_each():
    x = jnp.ones((3, 3))
    assert hlo.count_top_level_ops(lambda a, b: a @ b, x, x) == 1
    assert hlo.count_top_level_ops(lambda a, b: (a @ b) @ b, x, x) == 2


def test_identity_costs_one_copy_and_not_the_parameter():
    # The output buffer is a copy of the (donation-free) input: one op; the parameter is free.
    assert hlo.op_breakdown(lambda x: x, jnp.ones(3)) == {"copy": 1}


def test_cholesky_custom_call_is_counted_by_target():
    counts = hlo.op_breakdown(jnp.linalg.cholesky, jnp.eye(3, dtype=jnp.float64))
    assert counts["custom-call:lapack_dpotrf_ffi"] == 1


def test_latency_measures_the_call():
    stats = timing.latency(lambda: time.sleep(0.002), n_calls=15, warmup=1)
    assert stats.n_calls == 15
    assert 2000.0 <= stats.median_us < 50_000.0  # sleep(2 ms) never returns early
    assert stats.min_us <= stats.median_us <= stats.p99_us


def test_host_copy_waits_and_returns_numpy():
    out = timing._host({"a": jax.jit(lambda x: x + 1.0)(np.ones(3)), "b": 2.0})
    assert type(out["a"]) is np.ndarray and np.array_equal(out["a"], np.full(3, 2.0))


def test_throughput_counts_states():
    r = timing.throughput(lambda x: time.sleep(0.01) or x, np.zeros((500, 7)), repeats=3)
    assert r.batch == 500
    assert r.states_per_s == pytest.approx(500 / r.seconds_per_call)
    assert r.states_per_s < 500 / 0.01


def test_bench_cli_registers_every_module(monkeypatch):
    from gen3jax.cli import bench as bench_cli
    from gen3jax.cli import bench_dynamics, build_parser

    assert set(bench_cli.available()) == set(bench_cli.SUBCOMMANDS)
    monkeypatch.setitem(bench_cli.SUBCOMMANDS, "not_written_yet", "gen3jax.cli.bench_not_written_yet")
    with pytest.raises(ModuleNotFoundError):  # a missing module is an error, never silently left out
        bench_cli.available()
    monkeypatch.delitem(bench_cli.SUBCOMMANDS, "not_written_yet")
    args = build_parser().parse_args(["bench", "dynamics", "--n-calls", "5", "--batch", "8", "--no-startup"])
    assert args.func is bench_dynamics.run and args.batch == [8] and args.n_calls == 5 and not args.strict


def test_bench_report_targets_and_table():
    from gen3jax.bench import dynamics
    from gen3jax.cli.bench_dynamics import format_report

    lat = {"median_us": 50.0, "p99_us": 80.0, "min_us": 40.0, "n_calls": 100}
    report = {
        "device": "CPU",
        "dtype": "float64",
        "latency_us": {
            "gen3jax forward_dynamics": {**lat, "over_aba": 5.0},
            "Pinocchio aba": {**lat, "median_us": 10.0, "over_aba": 1.0},
        },
        "ops": {"forward_dynamics": 41},
        "ops_breakdown": {"forward_dynamics": {"fusion:kLoop": 41}},
        "throughput": [],
        "startup": None,
    }
    targets = {t["name"]: t["passed"] for t in dynamics._targets(report)}
    assert targets == {
        "forward_dynamics top-level ops": False,  # 41 > 40
        "forward_dynamics median [us]": True,
        "forward_dynamics / Pinocchio aba": True,
    }
    report["targets"] = dynamics._targets(report)
    text = format_report(report)
    assert "FAIL" in text and "fusion:kLoop 41" in text
