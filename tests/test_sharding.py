"""Data parallelism: a run sharded over 4 (simulated CPU) devices equals the 1-device run."""

import os
import subprocess
import sys
import textwrap

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = textwrap.dedent("""
    import tempfile
    import jax, numpy as np
    from rme_jax import driver, ppo
    from rme_jax.encoder import EncoderConfig
    assert len(jax.devices()) == 4, jax.devices()
    cfg = ppo.Config(total_env_steps=16 * 10 * 2 * 2, num_envs=16, unroll_length=10,
                     rollouts_per_iteration=2, num_minibatches=2, update_epochs=2,
                     chunk_iterations=2, eval_envs=0,
                     encoder=EncoderConfig(kind="rme", d_model=16, num_heads=2, ff_dim=16, hidden=(16,)),
                     policy_hidden=(16,), value_hidden=(16,))
    spec = driver.RunSpec(env="probe-reach", algo="ppo", algo_config=cfg, num_seeds=2)
    one = driver.run(spec, tempfile.mkdtemp(), progress=False, devices=1)
    four = driver.run(spec, tempfile.mkdtemp(), progress=False, devices=4)
    obs = four.rollout.env_state.obs
    assert obs.sharding.spec[1] == "env", obs.sharding             # [seed, env, obs]: envs split
    assert {s.data.shape for s in obs.addressable_shards} == {(2, 4, 3)}, obs.addressable_shards
    w = jax.tree.leaves(four.params)[0]
    assert all(p is None for p in w.sharding.spec), w.sharding      # parameters replicated
    for x, y in zip(jax.tree.leaves(one.params), jax.tree.leaves(four.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-4, rtol=1e-4)
    print("OK")
""")


def test_sharded_run_matches_single_device_run():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, cwd=ROOT, capture_output=True,
                         text=True, timeout=900)
    assert out.returncode == 0 and "OK" in out.stdout, out.stdout[-2000:] + out.stderr[-4000:]
