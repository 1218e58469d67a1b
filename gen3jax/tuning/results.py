"""A tuning run's ``results.json``: written atomically, read back with one clear error, and its text report."""

from __future__ import annotations

import json
import pathlib

from gen3jax.files import write_text_atomic
from gen3jax.tuning.config import GRADIENT_LABELS


def write_results(out: pathlib.Path, results: dict) -> None:
    write_text_atomic(out / "results.json", json.dumps(results, indent=1, default=float) + "\n")


def read_json(path: pathlib.Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path} is not a JSON object")
    return doc


def report(results: dict) -> str:
    """A text summary of the results of :func:`gen3jax.tuning.run.run`."""
    a = results["adam"]
    wall = "" if a.get("wall_s") is None else f", {a['wall_s']:.0f} s"
    gradient = GRADIENT_LABELS.get(a.get("optimizer", "adam"), "Adam")
    lines = []
    if a.get("losses"):
        lines.append(f"{gradient}: train loss {a['losses'][0]:.4g} -> best {a['best_loss']:.4g} "
                     f"({a['env_steps']} env-steps{wall})")
    if a.get("selection"):
        sel = a["selection"]
        lines.append(f"{gradient} selection (held-out pool, {sel['env_steps']} env-steps apart from the budget): "
                     f"iterates {sel['iterations']}, losses {', '.join(f'{v:.4g}' for v in sel['losses'])}; "
                     f"returned iterate {sel['chosen']}")
    for name, label in (("cmaes", "CMA-ES"), ("random_search", "random search")):
        if name in results:
            r = results[name]
            lines.append(f"{label}: train loss {r['losses'][0]:.4g} -> best {r['best_loss']:.4g} "
                         f"({r['env_steps']} env-steps, {r['wall_s']:.0f} s)")
    val = results.get("validation")
    if val:
        keys = list(next(iter(val.values())))
        backend = results.get("validation_backend", "the CPU SimArm")
        lines.append(f"validation on {backend} (held-out scenarios):")
        width = max(len(k) for k in keys)
        lines.append(f"{'metric':>{width}} " + " ".join(f"{k:>14}" for k in val))
        for k in keys:
            lines.append(f"{k:>{width}} " + " ".join(f"{val[c][k]:>14.4g}" for c in val))
        for name, c in results["comparison"].items():
            lines.append(f"{name}: validation loss {100 * c['change']['trajectory_loss']:+.1f} % vs defaults; "
                         f"worse by > 5 %: {', '.join(c['worse']) or 'none'}")
    if results.get("gradient_over_cmaes_env_steps") is not None:
        lines.append(f"gradient_over_cmaes_env_steps: {results['gradient_over_cmaes_env_steps']:.3g} (env-steps "
                     f"{gradient} needs to reach CMA-ES's best validation loss, over CMA-ES's own)")
    if "cpu_spot_check" in results:
        c = results["cpu_spot_check"]
        for name in ("defaults", "tuned"):
            d = c[name]
            diff = "--" if d["max_abs_diff"] is None else f"{d['max_abs_diff']:.3g}"
            lines.append(f"CPU SimArm spot check, {name} ({c['scenarios']} scenarios): |loss CPU - loss MJX| <= "
                         f"{diff}; the loop stopped the arm in {len(d['stopped'])}")
    return "\n".join(lines)
