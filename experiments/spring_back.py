"""The spring-back at a limit on a "true" arm against its calibrated twin (issue 24, item 4).

The true arm is the simulated unknown arm of ``gen3jax calibrate`` (:func:`gen3jax.sessions.calibrate.unknown_arm`,
seed 0: inertias +-20 %, friction, armature, offsets, a 35 ms servo lag and a softer servo, Kv 50 / 5 N m s/rad and
Ki 600 / 60 N m/rad against the plant's 60 / 6 and 900 / 90). It is calibrated as the command does (the load hold's
pushes included), or ``--calibration FILE`` is read. Then ``bench feel``'s pulls into a limit (``--rows``; default
the randomised ``r003_limit_pull`` at 10 Hz and the matrix's ``near_j4_limit_1000Hz``) run three times through
:func:`gen3jax.bench.feel.collect`: on the true arm (the truth written as a calibration: its inertials, friction,
armature, offsets, servo and latency), on the calibrated twin, and on the nominal twin (no calibration). Printed
and written to ``spring_back.json``: each row's tool motion after the let-go [m] and samples past a limit, and the
fitted stiffness against the truth per joint. Run::

    python experiments/spring_back.py [--calibration FILE] [--rows NAME ...] [--out DIR] [--quick]

``--quick``: the 10 Hz row alone, the calibration's excitation at 4 s. The controller's model is each arm's own
(the truth's inertials on the true arm, the fit's on the twin): ``collect`` makes both from one calibration.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

OUT = pathlib.Path("runs/experiments/spring_back")
ROWS = ("r003_limit_pull", "near_j4_limit_1000Hz")


def calibrate_unknown_arm(model, period_s: float, seed: int = 0):
    """``gen3jax calibrate``'s simulated run: the unknown arm with the load hold's pushes, at 1 kHz."""
    from gen3jax.calibration.excitation import design_excitation
    from gen3jax.model import pose
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.sessions.calibrate import calibrate, simulated_load, unknown_arm

    truth, options = unknown_arm(model, seed=seed)
    exc = design_excitation(model, period_s=period_s, seed=seed)
    arm = SimArm(truth, hand="none", seed=seed, pushes=simulated_load(model, exc, 1000.0, pose("home"), seed=seed),
                 **options)
    cal, _ = calibrate(arm, model, excitation=exc, rate_hz=1000.0, seed=seed)
    return cal


def truth_calibration(model, cal, seed: int = 0):
    """The unknown arm's truth as a :class:`gen3jax.calibration.file.Calibration` (``cal``'s fields replaced):
    what ``collect`` then builds is the true arm, servo gains and latency included."""
    from gen3jax.sessions.calibrate import UNKNOWN_ARM, unknown_arm

    truth, options = unknown_arm(model, seed=seed)
    u = UNKNOWN_ARM
    dyn = cal.dynamics._replace(mass=np.asarray(truth.mass, float), L_c=np.asarray(truth.L_c, float),
                                L_I=np.asarray(truth.L_I, float), viscous=np.asarray(u["damping"], float),
                                coulomb=np.zeros(7), armature=np.asarray(options["armature"], float),
                                sensor_offset=np.asarray(options["sensor"].offset0, float), sensor_scale=np.ones(7))
    one = np.ones(7)
    servo = cal.servo._replace(lag_s=u["tau_lag_s"] * one, delay_s=u["latency_ms"] * 1e-3 * one, gain=one,
                               kv=np.asarray(u["Kv"], float), ki=np.asarray(u["Ki"], float), kv_std=0 * one,
                               ki_std=0 * one, load_nm=100.0 * one)
    return cal._replace(dynamics=dyn, servo=servo, arm={"robot": "the unknown arm's truth"})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--calibration", type=pathlib.Path, metavar="FILE", help="a calibration of the unknown arm "
                   "(seed 0) to use instead of calibrating it here")
    p.add_argument("--rows", nargs="+", default=list(ROWS), metavar="NAME", help=f"bench feel rows (default {ROWS})")
    p.add_argument("--out", type=pathlib.Path, default=OUT, metavar="DIR", help=f"output folder (default {OUT})")
    p.add_argument("--quick", action="store_true", help="the 10 Hz row alone, a 4 s excitation")
    args = p.parse_args(argv)
    import gen3jax

    gen3jax.enable_float64()
    from gen3jax.bench.feel import collect
    from gen3jax.calibration.file import read_calibration, write_calibration
    from gen3jax.calibration.servo import stiffness_seen
    from gen3jax.model import gen3
    from gen3jax.sessions.calibrate import UNKNOWN_ARM

    model = gen3()
    rows = ROWS[:1] if args.quick else args.rows
    if args.quick:
        print("quick: the 10 Hz row alone, a 4 s excitation")
    cal = (read_calibration(args.calibration) if args.calibration is not None
           else calibrate_unknown_arm(model, 4.0 if args.quick else 12.0))
    args.out.mkdir(parents=True, exist_ok=True)
    if args.calibration is None:
        write_calibration(args.out / "calibration.json", cal)
    arms = {"true": truth_calibration(model, cal), "calibrated twin": cal, "nominal twin": None}
    seen = stiffness_seen(cal.servo)
    report = {"stiffness": {"fitted": np.asarray(cal.servo.ki).tolist(), "std": np.asarray(cal.servo.ki_std).tolist(),
                            "seen": seen.tolist(), "truth": list(UNKNOWN_ARM["Ki"])}, "rows": {}}
    print("Ki [N m/rad] fitted | truth: " + "  ".join(
        f"{k:.0f}+-{s:.0f}|{t:.0f}" if ok else f"-|{t:.0f}"
        for k, s, ok, t in zip(cal.servo.ki, cal.servo.ki_std, seen, UNKNOWN_ARM["Ki"], strict=True)))
    for name in rows:
        report["rows"][name] = {}
        for arm, c in arms.items():
            row = collect(only=name, calibration=c)["rows"][0]
            figures = {k: row.get(k) for k in ("release_motion_m", "limit_violations", "peak_force_N", "stop_reason")}
            report["rows"][name][arm] = figures
            motion = figures["release_motion_m"]
            print(f"{name} on the {arm}: let-go motion "
                  f"{'-' if motion is None else format(1e3 * motion, '.3f')} mm, "
                  f"{figures['limit_violations']} samples past a limit, peak {figures['peak_force_N']:.1f} N, "
                  f"stop {figures['stop_reason']}")
    (args.out / "spring_back.json").write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.out / 'spring_back.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
