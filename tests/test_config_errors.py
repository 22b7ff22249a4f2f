"""Inconsistent configs and layouts are refused at construction, each with a message that says
what is wrong (no compile: these run in milliseconds)."""

import dataclasses
import json

import pytest

import train
from rme_jax import ppo, sharding
from rme_jax.encoder import EncoderConfig
from rme_jax.sensors import Sensor, SensorLayout
from rme_jax.tdmpc2 import Config as TDConfig


def test_ppo_minibatches_must_divide_the_rollout_batch():
    with pytest.raises(ValueError, match=r"num_envs \* rollouts_per_iteration = 24 is not divisible "
                                         r"by num_minibatches = 5"):
        ppo.Config(num_envs=8, rollouts_per_iteration=3, num_minibatches=5)
    ppo.Config(num_envs=8, rollouts_per_iteration=3, num_minibatches=4)  # 24 / 4: accepted


@pytest.mark.parametrize("field,value,message", [
    ("mask_source", "replay", "mask_source must be one of"),
    ("eval_action", "best", "eval_action must be one of"),
    ("latent_dim", 20, "latent_dim 20 is not a multiple of simnorm_dim 8"),
    ("num_elites", 0, r"num_elites must lie in \[1, num_samples\]"),
    ("num_pi_trajs", 512, r"num_pi_trajs must lie in \[0, num_samples\)"),
    ("num_q", 1, "num_q must be at least 2"),
])
def test_tdmpc2_config_checks(field, value, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(TDConfig(), **{field: value})


def test_stored_training_masks_need_acting_masks():
    with pytest.raises(ValueError, match="all present without act_dropout=True"):
        TDConfig(mask_source="stored")
    TDConfig(mask_source="stored", act_dropout=True)
    TDConfig(mask_source="stored", dropout=False)  # no dropout at all: nothing to store


def test_encoder_heads_must_divide_the_model_width():
    with pytest.raises(ValueError, match="d_model 30 is not divisible by num_heads 4"):
        EncoderConfig(d_model=30, num_heads=4)
    with pytest.raises(ValueError, match="init_std must be > 0 or None, got 0.0"):
        EncoderConfig(init_std=0.0)


def test_layouts_are_validated():
    a, b = Sensor("a", (0,)), Sensor("b", (1,))
    with pytest.raises(ValueError, match="duplicate sensor names"):
        SensorLayout((a, Sensor("a", (1,))), 2)
    with pytest.raises(ValueError, match=r"must cover 0..2 exactly once, got \[0, 1\]"):
        SensorLayout((a, b), 3)
    with pytest.raises(ValueError, match="at least one droppable sensor"):
        SensorLayout((Sensor("a", (0,), droppable=False),), 1)
    for name in ("none", "all", "each"):  # the failure-spec keywords
        with pytest.raises(ValueError, match="sensor names may not be one of"):
            SensorLayout((a, Sensor(name, (1,))), 2)
    assert SensorLayout((a, b), 2).droppable_names == ("a", "b")


def test_sharding_asks_for_devices_that_exist_and_an_even_split():
    with pytest.raises(ValueError, match="asked for 64 devices, 1 present"):
        sharding.make_mesh(64)
    assert sharding.make_mesh(1) is None
    sharding.check_divisible(7, None)  # one device: anything goes


def env_set_refused(env_name, item, match, error=SystemExit):
    with pytest.raises(error, match=match):
        train._parse_env_sets(env_name, [item])


def test_env_set_needs_a_known_field_and_an_equals_sign():
    env_set_refused("walker-walk", "episode_length", "--env-set expects FIELD=VALUE, got 'episode_length'")
    env_set_refused("walker-walk", "legs=3", "unknown field 'legs' of .*; valid: .*episode_length")
    env_set_refused("walker-walk", "physics=warp", "unknown physics preset 'warp'")
    assert train._parse_env_sets("walker-walk", ["episode_length=7"]) == {"episode_length": 7}


def test_env_set_reaches_a_nested_config_and_its_checks():
    from envs.cassie import CassieConfig, RewardConfig
    from rme_jax import driver

    w = "0.1,0.1,0.1,0.1,0.15,0.1,0.15,0.1,0.05,0.05"
    out = train._parse_env_sets("cassie", [f"reward.weights={w}", "reward.yaw_rate_scale=0.2"])
    want = RewardConfig(weights=(0.1, 0.1, 0.1, 0.1, 0.15, 0.1, 0.15, 0.1, 0.05, 0.05), yaw_rate_scale=0.2)
    assert out == {"reward": want}
    assert CassieConfig().reward != want  # not the default
    import envs
    assert envs.make("cassie", **out).config.reward == want
    env_set_refused("cassie", "reward.weights=0.5,0.5,0.5,0,0,0,0,0,0,0", "summing to 1")
    env_set_refused("cassie", "reward.bonus=1", "unknown field 'bonus' of RewardConfig; valid: .*weights")
    env_set_refused("cassie", "episode_length.x=1", "'episode_length' of CassieConfig has no fields")
    # the run directory's config.json keeps it, and a resume rebuilds the same env config
    spec = driver.RunSpec(env="cassie", algo="ppo", algo_config=ppo.Config(), env_overrides=out)
    again = driver.RunSpec.from_json(json.loads(json.dumps(spec.to_json())))
    assert driver._env_overrides("cassie", again.env_overrides) == {"reward": want}


def test_env_set_names_cassies_turning_reward_as_the_fine_tuned_run_used_it():
    """`--env-set reward=turning` is the reward the 2026-12-21 fine-tuning ran under, as its
    config.json (kept in benchmarks/results) recorded it field by field."""
    from envs.cassie import RewardConfig
    from rme_jax import driver

    kept = json.load(open("benchmarks/results/ppo_cassie_ft_h200_20261221_config.json"))
    recorded = driver._env_overrides("cassie", kept["env_overrides"])["reward"]
    assert train._parse_env_sets("cassie", ["reward=turning"]) == {"reward": recorded}
    assert recorded != RewardConfig() and train._parse_env_sets("cassie", ["reward=default"]) == {"reward": RewardConfig()}
    edited = train._parse_env_sets("cassie", ["reward=turning", "reward.yaw_rate_scale=0.2"])["reward"]
    assert edited == dataclasses.replace(recorded, yaw_rate_scale=0.2)
    env_set_refused("cassie", "reward=sprint", "unknown reward preset 'sprint' for cassie; valid: default, turning")
    # edited from overrides already in force (eval.py --env-set on a fine-tuned run), not the default
    import envs
    on_top = envs.parse_env_sets("cassie", ["reward.yaw_rate_scale=0.2"], base={"reward": recorded})
    assert on_top == {"reward": edited}
    assert envs.parse_env_sets("cassie", ["reward.yaw_rate_scale=0.2"])["reward"] == RewardConfig(yaw_rate_scale=0.2)
