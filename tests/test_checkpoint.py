"""Checkpoints: exact round trip, interrupted saves ignored, clear errors on bad input."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rme_jax.checkpoint import CheckpointError, Checkpointer


def _state(scale=1.0, width=3):
    return {"params": {"w": scale * jnp.arange(width, dtype=jnp.float32)},
            "key": jax.random.PRNGKey(4), "step": jnp.int32(7), "empty": jnp.zeros((0, 2))}


def test_round_trip_is_exact_including_empty_arrays(tmp_path):
    ck = Checkpointer(str(tmp_path))
    ck.save(1, _state(), {"env": "walker-walk", "algo": "ppo"})
    out, meta = ck.restore(_state(0.0), expect={"env": "walker-walk"})
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(_state())):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype and a.shape == b.shape
    assert meta["step"] == 1 and meta["algo"] == "ppo"


def test_interrupted_save_leaves_previous_checkpoint_usable(tmp_path):
    ck = Checkpointer(str(tmp_path))
    ck.save(1, _state(1.0), {})
    ck.save(2, _state(2.0), {})
    # What a save killed midway leaves behind: orbax's temporary directory, never renamed.
    os.makedirs(tmp_path / "3.orbax-checkpoint-tmp-1234" / "state")
    (tmp_path / "3.orbax-checkpoint-tmp-1234" / "state" / "partial").write_bytes(b"\0" * 10)
    ck2 = Checkpointer(str(tmp_path))
    assert ck2.latest_step() == 2
    out, _ = ck2.restore(_state())
    np.testing.assert_array_equal(out["params"]["w"], [0.0, 2.0, 4.0])


def test_corrupt_checkpoint_gives_a_clear_error_and_keeps_the_previous(tmp_path):
    ck = Checkpointer(str(tmp_path))
    ck.save(1, _state(1.0), {})
    ck.save(2, _state(2.0), {})
    for root, _, files in os.walk(tmp_path / "2" / "state"):
        for f in files:
            with open(os.path.join(root, f), "wb") as fh:
                fh.write(b"garbage")
    with pytest.raises(CheckpointError, match=r"unreadable.*Earlier checkpoints kept: \[1\]"):
        ck.restore(_state())
    out, _ = ck.restore(_state(), step=1)
    np.testing.assert_array_equal(out["params"]["w"], [0.0, 1.0, 2.0])


def test_mismatched_env_or_network_is_refused(tmp_path):
    ck = Checkpointer(str(tmp_path))
    ck.save(5, _state(), {"env": "walker-walk", "algo": "ppo"})
    with pytest.raises(CheckpointError, match="env='walker-walk'.*env='cassie'"):
        ck.restore(_state(), expect={"env": "cassie"})
    with pytest.raises(CheckpointError, match="does not match this network"):
        ck.restore(_state(width=4))
    with pytest.raises(CheckpointError, match="no checkpoint at step 9"):
        ck.restore(_state(), step=9)
    with pytest.raises(CheckpointError, match="no checkpoint in"):
        Checkpointer(str(tmp_path / "empty")).restore(_state())


SAVE_ON_SECOND_DEVICE = """
import sys, jax, jax.numpy as jnp
sys.path.insert(0, {root!r})
from rme_jax.checkpoint import Checkpointer
dev = jax.devices()[1]
state = {{"w": jax.device_put(jnp.arange(3.0), dev), "k": jax.device_put(jnp.int32(5), dev)}}
Checkpointer({path!r}).save(2, state, {{"env": "walker-walk"}})
"""


def test_a_checkpoint_saved_on_another_device_topology_restores_here(tmp_path):
    """A run saved on a GPU (or on several devices) must restore on a one-CPU machine: the saved
    arrays record a device ('cuda:0', here 'cpu:1') that this process does not have."""
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    subprocess.run([sys.executable, "-c", SAVE_ON_SECOND_DEVICE.format(root=root, path=str(tmp_path))],
                   env=env, check=True, capture_output=True)
    # the save records the other device (orbax's sharding file), which this process lacks
    recorded = json.load(open(os.path.join(str(tmp_path), "2", "state", "_sharding")))
    assert {json.loads(v)["device_str"] for v in recorded.values()} == {"cpu:1"}
    assert "cpu:1" not in {str(d) for d in jax.devices()}
    out, meta = Checkpointer(str(tmp_path)).restore(
        {"w": jax.ShapeDtypeStruct((3,), jnp.float32), "k": jax.ShapeDtypeStruct((), jnp.int32)})
    np.testing.assert_array_equal(out["w"], np.arange(3.0))
    assert int(out["k"]) == 5 and meta["env"] == "walker-walk"
