"""Interaction detection on synthetic signals with known crossing times: N consecutive samples, hysteresis,
per-joint levels, and the jitted scan equal to the plain loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax.control import detect
from gen3jax.model import gen3

MODEL = gen3()
DT = 1e-3


def params(n_detect=5, n_release=50, enter=2.0, exit_ratio=0.5):
    return detect.detector_params(MODEL, "momentum", DT, enter=enter, exit_ratio=exit_ratio,
                               detect_s=n_detect * DT, hold_s=n_release * DT)


@jax.jit
def run(p, xs):
    """Active flag after every sample of xs, shape (n,) (lax.scan of detector_step)."""

    def body(state, x):
        state = detect.detector_step(p, state, x)
        return state, state.active

    return jax.lax.scan(body, detect.detector_init(), xs)[1]


def on_joint(values, joint=1):
    x = np.zeros((len(values), 7))
    x[:, joint] = values
    return jnp.asarray(x)


def edges(active):
    a = np.asarray(active, int)
    d = np.diff(np.concatenate([[0], a]))
    return list(np.flatnonzero(d == 1)), list(np.flatnonzero(d == -1))


def test_contact_after_n_samples_above_the_entry_level():
    # A ramp x_i = 0.01 i + 0.005 N m: first above 2 N m at i = 200 (2.005; i = 199 gives 1.995).
    x = on_joint(0.01 * np.arange(400) + 0.005)
    rises, falls = edges(run(params(n_detect=5), x))
    assert rises == [200 + 4] and falls == []  # samples 200..204 are the 5 in a row


def test_exact_crossing_sample():
    values = np.zeros(300)
    values[100:] = 2.5  # above the 2 N m entry level from sample 100 on
    rises, falls = edges(run(params(n_detect=5), on_joint(values)))
    assert rises == [104] and falls == []  # the 5th sample in a row above the level declares contact


def test_short_spikes_never_trigger():
    values = np.zeros(400)
    for start in (50, 150, 250):
        values[start:start + 4] = 10.0  # 4 samples above, N = 5
    values[300:304] = -10.0  # negative as well: |x| is tested
    assert not np.any(np.asarray(run(params(n_detect=5), on_joint(values))))


def test_hysteresis_and_hold_time():
    p = params(n_detect=5, n_release=50, enter=2.0, exit_ratio=0.5)
    values = np.zeros(600)
    values[100:200] = 3.0  # contact: declared at 104
    values[200:300] = 1.5  # between exit (1.0) and entry (2.0): nothing changes
    values[300:349] = 0.5  # 49 samples below exit: still held
    values[349:352] = 1.2  # back above exit: the hold timer restarts
    values[352:] = 0.2  # 50 samples below exit end contact at 352 + 49 = 401
    rises, falls = edges(run(p, on_joint(values)))
    assert rises == [104]
    assert falls == [401]


def test_release_then_new_contact_needs_n_samples_again():
    p = params(n_detect=3, n_release=10)
    values = np.zeros(200)
    values[20:40] = 3.0
    values[60:80] = 3.0
    rises, falls = edges(run(p, on_joint(values)))
    assert rises == [22, 62] and falls == [49, 89]  # 40 + 10 - 1 and 80 + 10 - 1


def test_per_joint_levels_and_any_joint_triggers():
    enter = np.array([2.5, 2.5, 2.0, 2.0, 0.8, 0.8, 0.6])
    p = detect.detector_params(MODEL, enter=enter, detect_s=3 * DT, hold_s=10 * DT)
    x = np.zeros((100, 7))
    x[10:, 0] = 2.4  # below joint 1's level: nothing
    assert not np.any(np.asarray(run(p, jnp.asarray(x))))
    x[50:, 6] = 0.65  # above joint 7's 0.6
    rises, _ = edges(run(p, jnp.asarray(x)))
    assert rises == [52]
    # Exit needs every joint below its own exit level: joint 1 at 2.4 > 1.25 keeps contact.
    x[60:, 6] = 0.0
    assert edges(run(p, jnp.asarray(x))) == ([52], [])


def test_scan_equals_the_python_loop_and_vmaps():
    rng = np.random.default_rng(0)
    xs = rng.normal(scale=1.2, size=(3, 500, 7))  # noisy signals with many crossings
    p = params(n_detect=4, n_release=20, enter=2.0)
    batched = np.asarray(jax.vmap(lambda x: run(p, x))(jnp.asarray(xs)))
    step = jax.jit(detect.detector_step)
    for b in range(3):
        state, loop = detect.detector_init(), []
        for x in xs[b]:
            state = step(p, state, x)
            loop.append(bool(state.active))
        np.testing.assert_array_equal(batched[b], loop)
    assert batched.any() and not batched.all()  # the test signal really switches


def test_acceleration_signal_is_the_backward_difference():
    qd0, qd1 = jnp.arange(7.0), jnp.arange(7.0) + 0.004
    np.testing.assert_allclose(detect.acceleration_signal(qd1, qd0, DT), 4.0, rtol=1e-9)
    p = detect.detector_params(MODEL, "acceleration", DT)
    np.testing.assert_allclose(p.enter, detect.ACCEL_ENTER)
    assert float(detect.detection_score(p, jnp.full(7, 2.0))) == pytest.approx(0.5)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"signal": "force"}, "signal"),
        ({"enter": -1.0}, "enter"),
        ({"enter": [1.0, 2.0]}, "enter"),
        ({"exit_ratio": 1.0}, "exit_ratio"),
        ({"hold_s": 0.0}, "hold_s"),
    ],
)
def test_bad_levels_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        detect.detector_params(MODEL, **kwargs)


def test_expected_speed_is_the_servo_lag_and_cancels_commanded_acceleration():
    lag, u = 0.025, jnp.full(7, 0.5)
    v, vs = jnp.zeros(7), []
    for _ in range(100):
        v = detect.expected_speed(v, u, lag, DT)
        vs.append(v)
    # Exact zero-order-hold discretisation: v_n = u (1 - exp(-n dt / T)).
    np.testing.assert_allclose(vs[-1], 0.5 * (1 - np.exp(-100 * DT / lag)), rtol=1e-12)
    # An arm that follows the model exactly gives no acceleration signal, however hard it accelerates.
    x = detect.acceleration_signal(vs[-1], vs[-2], DT, vs[-1], vs[-2])
    np.testing.assert_allclose(x, 0.0, atol=1e-12)
    assert float(jnp.max(jnp.abs(detect.acceleration_signal(vs[1], vs[0], DT)))) > 10.0  # the plain one: 19 rad/s^2
