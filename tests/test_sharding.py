"""The batch sharded over 4 (fake CPU) devices gives the results of 1 device, with no code change.

Runs in a subprocess: the device count is fixed when JAX starts
(``XLA_FLAGS=--xla_force_host_platform_device_count=4``).
"""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from gen3jax.sim import sharding

SCRIPT = textwrap.dedent(
    """
    import json
    import os
    import jax
    import numpy as np
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", os.environ["GEN3JAX_TEST_CACHE"])  # the suite's cache
    from gen3jax.control.joint import default_gains
    from gen3jax.model import gen3
    from gen3jax.sim import mjx_rollout, scenarios, sharding

    model = gen3()
    plant, gains = mjx_rollout.make_plant(model), default_gains(model)
    dist = scenarios.ScenarioDist(horizon_s=0.5, hand_start_s=0.0, hand_move_s=0.1, push_onset=(0.02, 0.05),
                           push_duration=(0.02, 0.1), delay=(0, 3))
    scn = scenarios.sample(dist, 3, 0, model)            # 3 scenarios: padded to 4 for 4 devices
    cfg = mjx_rollout.RolloutConfig(n_steps=200, max_delay=3)
    _, one = mjx_rollout.simulate(plant, cfg, gains, scn)  # one device, no mesh
    mesh = sharding.batch_mesh()
    try:
        sharding.shard(scn, mesh)
        refused = False
    except ValueError:
        refused = True
    padded, n = sharding.pad(scn, mesh.size)
    _, four = mjx_rollout.simulate(sharding.replicate(plant, mesh), cfg, sharding.replicate(gains, mesh),
                                   sharding.shard(padded, mesh))
    diff = max(float(np.abs(np.asarray(a)[:n] - np.asarray(b)).max()) for a, b in
               zip(jax.tree.leaves(four), jax.tree.leaves(one)))
    print(json.dumps(dict(devices=jax.device_count(), mesh=mesh.size, n=n, padded=padded.n, diff=diff, refused=refused,
                          out_devices=len(four.W_p_T.sharding.device_set),
                          moved=float(np.abs(np.asarray(one.W_p_T) - np.asarray(one.W_p_T)[:, :1]).max()))))
    """
)


@pytest.mark.slow
def test_four_devices_match_one():
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"  # the suite's, and 4 devices
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu",
               GEN3JAX_TEST_CACHE=jax.config.jax_compilation_cache_dir)
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4 and out["mesh"] == 4 and out["out_devices"] == 4
    assert out["n"] == 3 and out["padded"] == 4 and out["refused"]  # 3 scenarios do not split over 4 devices
    assert out["moved"] > 1e-3  # the scenarios do something
    # The same float64 program on each slice; XLA may fuse a partitioned program differently, so allow
    # rounding-level differences (measured: 0 here).
    assert out["diff"] < 1e-10


def test_pad_and_shard_errors():
    import jax.numpy as jnp

    tree = {"a": jnp.arange(6.0).reshape(3, 2), "b": jnp.arange(3)}
    padded, n = sharding.pad(tree, 4)
    assert n == 3 and padded["a"].shape == (4, 2)
    np.testing.assert_array_equal(np.asarray(padded["b"]), [0, 1, 2, 2])
    assert sharding.pad(tree, 3)[0] is tree
    with pytest.raises(ValueError, match="empty"):
        sharding.pad({"a": jnp.zeros((0, 2))}, 2)
    mesh = sharding.batch_mesh()
    assert sharding.shard(tree, mesh)["a"].shape == (3, 2)  # one device: no constraint
    with pytest.raises(ValueError, match="no devices"):
        sharding.batch_mesh([])
