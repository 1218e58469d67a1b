"""The whole verification (``gen3jax verify``): the autodiff dynamics against finite differences,
MuJoCo, Pinocchio and pyKinovaGen3.

Float64 is switched on (``gen3jax.enable_float64()``) at the start of :func:`run_verify`, before
any model is built: the tolerances of :mod:`gen3jax.verify.compare` are float64 tolerances.
"""

from __future__ import annotations

import importlib.util
import json
import time


def collect(n: int = 20, seed: int = 0, variant: str = "v12", energy_seconds: float = 2.0) -> dict:
    """Run every check on ``n`` seeded random states; returns the report as a JSON-ready dict.

    ``energy_seconds`` is the length of the passive simulation of the energy check [s].

    Keys: ``n, seed, variant, dtype, checks`` (list of :class:`~gen3jax.verify.compare.Check`
    as dicts), ``fd_sweep`` (error against the step), ``skipped`` (reference -> reason),
    ``seconds`` and ``passed`` (every check with a verdict passed).
    """
    import dataclasses

    import gen3jax

    gen3jax.enable_float64()
    from gen3jax.model import gen3
    from gen3jax.verify import compare

    t0 = time.perf_counter()
    model = gen3(variant)
    states = compare.random_states(model, n, seed)
    ad = compare.autodiff(model, states)
    checks, sweep = compare.compare_fd(model, states, ad)
    skipped = {}
    optional = (
        ("MuJoCo", ("mujoco",), lambda: compare.compare_mujoco(model, states, ad)),
        ("Pinocchio", ("pinocchio",), lambda: compare.compare_pinocchio(model, states, ad)),
        ("pyKinovaGen3", ("kinova_gen3",), lambda: compare.compare_pykinova(states, variant)),
    )
    for name, modules, run in optional:
        missing = [m for m in modules if importlib.util.find_spec(m) is None]
        if missing:
            skipped[name] = f"not installed ({', '.join(missing)}); pip install gen3jax[test]"
        elif name == "pyKinovaGen3" and variant != "v12":
            skipped[name] = f"pyKinovaGen3 models the V12 parameter set only, not {variant!r}"
        else:
            checks += run()
    checks += compare.structure(model, states, ad)
    checks += compare.energy_drift(model, states, duration=energy_seconds)
    rows = [dataclasses.asdict(c) for c in checks]
    return {
        "n": n,
        "seed": seed,
        "variant": variant,
        "dtype": str(model.dtype),
        "checks": rows,
        "fd_sweep": sweep,
        "skipped": skipped,
        "seconds": time.perf_counter() - t0,
        "passed": all(r["passed"] is not False for r in rows),
    }


def _num(x) -> str:
    return "-" if x is None else f"{x:.2e}"


def format_report(report: dict) -> str:
    """The report as plain-text tables."""
    out = [
        f"gen3jax verify: variant {report['variant']}, {report['n']} random states (seed {report['seed']}), "
        f"{report['dtype']}",
        "",
        "Autodiff against finite differences (report's method), error against the step delta:",
        f"  {'delta':>7}  {'C qd abs':>9} {'C qd rel':>9}  {'G abs':>9} {'G rel':>9}  {'qdd abs':>9} {'qdd rel':>9}",
    ]
    for r in report["fd_sweep"]:
        out.append(
            f"  {r['delta']:7.0e}  {r['Cqd_abs']:9.2e} {r['Cqd_rel']:9.2e}  {r['G_abs']:9.2e} {r['G_rel']:9.2e}"
            f"  {r['qdd_abs']:9.2e} {r['qdd_rel']:9.2e}"
        )
    out += ["", f"  {'check':<46} {'abs err':>9} {'rel err':>9} {'tol':>9}  result  note"]
    section = None
    for c in report["checks"]:
        if c["section"] != section:
            section = c["section"]
            out.append(f"{section}:")
        verdict = {True: "pass", False: "FAIL", None: "info"}[c["passed"]]
        out.append(
            f"  {c['name']:<46} {_num(c['abs_err']):>9} {_num(c['rel_err']):>9} {_num(c['tol']):>9}  {verdict:<6}  "
            f"{c['note']}".rstrip()
        )
    for name, why in report["skipped"].items():
        out.append(f"{name}: skipped, {why}")
    n_fail = sum(c["passed"] is False for c in report["checks"])
    out += ["", f"{'PASSED' if report['passed'] else f'FAILED ({n_fail} checks)'} in {report['seconds']:.1f} s"]
    return "\n".join(out)


def run_verify(
    n: int = 20, seed: int = 0, variant: str = "v12", as_json: bool = False, energy_seconds: float = 2.0
) -> int:
    """Run the verification, print it (a table, or one JSON object); 0 if every tolerance holds, else 1."""
    report = collect(n, seed, variant, energy_seconds)
    print(json.dumps(report) if as_json else format_report(report))
    return 0 if report["passed"] else 1
