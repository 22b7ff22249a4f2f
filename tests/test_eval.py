"""Failure evaluation: eval.py end to end on a tiny probe run, the sweep API, schedules, noise,
clear errors, the commandability adapter and the benchmark tables (all on probe-reach, CPU)."""

import dataclasses
import json
import os
import shutil
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import eval as eval_cli
import envs
from rme_jax import driver, evaluation, ppo, runlog
from rme_jax import failure_eval as fe
from rme_jax.checkpoint import CheckpointError, Checkpointer
from rme_jax.encoder import EncoderConfig
from rme_jax.masks import failure_mask, single_failure_masks
from rme_jax.sensors import UnknownNameError

TINY = ppo.Config(
    total_env_steps=16 * 10 * 2 * 20, num_envs=16, unroll_length=10, rollouts_per_iteration=2,
    num_minibatches=2, update_epochs=2, chunk_iterations=10, reward_scaling=1.0, discount=0.9,
    learning_rate=3e-3, entropy_cost=1e-3, eval_envs=0,
    encoder=EncoderConfig(kind="rme", d_model=16, num_heads=2, ff_dim=16, hidden=(16,)),
    policy_hidden=(16,), value_hidden=(32,))
EPISODES, SEEDS = 8, 2


@pytest.fixture(scope="module")
def probe_run(tmp_path_factory):
    run_dir = str(tmp_path_factory.mktemp("eval") / "run")
    driver.run(driver.RunSpec(env="probe-reach", algo="ppo", algo_config=TINY), run_dir, progress=False)
    return run_dir


@pytest.fixture(scope="module")
def loaded(probe_run):
    run = fe.load_run(probe_run)
    evaluate = evaluation.make_evaluator(run.env, run.agent, EPISODES)
    return run, evaluate, jax.jit(evaluate)


def test_eval_cli_writes_its_files_and_agrees_with_make_evaluator(probe_run, loaded, capsys):
    run, _, evaluate = loaded
    assert eval_cli.main(["--run", probe_run, "--fail", "none;each;position,target",
                          "--episodes", str(EPISODES), "--seeds", str(SEEDS)]) == 0
    printed = capsys.readouterr().out
    assert "| position_copy |" in printed and "single failures: min" in printed
    tag = "none_each_position+target"
    for ext in ("json", "md", "png"):
        assert os.path.getsize(os.path.join(probe_run, f"eval_{tag}.{ext}")) > 0
    data = json.load(open(os.path.join(probe_run, f"eval_{tag}.json")))
    assert data["names"] == ["none", "target", "position", "position_copy", "position,target"]
    returns = np.asarray(data["returns"])
    assert returns.shape == (5, SEEDS, EPISODES)
    keys = jax.random.split(jax.random.PRNGKey(0), SEEDS)
    params = run.policy(0)
    for f, name in enumerate(data["names"]):
        mask = jnp.asarray(failure_mask(run.env.layout, name))
        for s in range(SEEDS):
            direct = np.asarray(evaluate(params, mask, keys[s])["return"])
            np.testing.assert_allclose(returns[f, s], direct, rtol=1e-5, atol=1e-5)
        row = data["rows"][f]
        assert row["failure"] == name
        assert row["return_mean"] == pytest.approx(returns[f].mean(), rel=1e-5)
        assert row["fall_rate"] == 0.0  # probe episodes only end at the time limit
    # The paper's min / max / mean is over single-sensor failures, not the combination.
    singles = {n: returns[i].mean() for i, n in enumerate(data["names"]) if n in run.env.layout.droppable_names}
    assert data["summary"]["mean"] == pytest.approx(np.mean(list(singles.values())), rel=1e-5)
    assert data["summary"]["min_sensor"] == min(singles, key=singles.get)
    assert "| position,target |" in open(os.path.join(probe_run, f"eval_{tag}.md")).read()
    # what it ran on, since the same keys give other returns on another CPU or library version
    machine = data["machine"]
    assert machine["jax"] == jax.__version__ and machine["platform"] == jax.devices()[0].platform
    assert machine["cpu"] and machine["mujoco"] and machine["mujoco-mjx"] == machine["mujoco"]
    assert "- machine: " in open(os.path.join(probe_run, f"eval_{tag}.md")).read()


def test_sweep_is_F_S_E_and_equals_evaluation_per_mask(loaded):
    run, evaluate, evaluate_jit = loaded
    names, masks = single_failure_masks(run.env.layout)
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    out = evaluation.sweep(evaluate, run.policy(0), jnp.asarray(masks), keys)
    assert out["return"].shape == (len(names), 3, EPISODES)
    assert out["fell"].shape == out["length"].shape == out["return"].shape
    for f in range(len(names)):
        for s in range(3):
            one = evaluate_jit(run.policy(0), jnp.asarray(masks[f]), keys[s])
            np.testing.assert_allclose(out["return"][f, s], one["return"], rtol=1e-5, atol=1e-5)
    summary = evaluation.summarize(names, out["return"])
    assert set(summary["per_failure"]) == set(names) and "retention" in summary


def test_failure_schedule_fails_only_from_t_fail_on(loaded):
    run, evaluate, _ = loaded
    length = run.env.config.episode_length
    target = jnp.asarray(failure_mask(run.env.layout, "target"))
    none = jnp.ones_like(target)
    labels, masks, t_fail, _ = evaluation.failure_grid(
        [("none", none), ("target", target)], t_fails=[0, length // 2, length])
    assert labels[3:] == ["target@t=0", f"target@t={length // 2}", f"target@t={length}"]
    out = evaluation.make_sweep(evaluate)(run.policy(0), jnp.asarray(masks), jax.random.PRNGKey(5)[None], t_fail)
    ret = np.asarray(out["return"])[:, 0]
    np.testing.assert_allclose(ret[5], ret[0], rtol=1e-6)  # failing at the end = never failing
    assert not np.allclose(ret[3], ret[0])  # failing from the start matters for this policy
    np.testing.assert_array_equal(np.asarray(out["fail_step"])[4, 0], length // 2)
    # Random onsets: one per episode in [0, length), reproducible from the key.
    rnd = jax.jit(evaluate)(run.policy(0), target, jax.random.PRNGKey(5), evaluation.RANDOM_FAIL_STEP)
    steps = np.asarray(rnd["fail_step"])
    assert steps.min() >= 0 and steps.max() < length and len(set(steps.tolist())) > 1


def test_noisy_sensors_change_returns_and_zero_noise_does_not(loaded):
    run, _, _ = loaded
    noisy = evaluation.make_evaluator(run.env, run.agent, EPISODES, mode="noisy")
    dead = evaluation.make_evaluator(run.env, run.agent, EPISODES)
    target = jnp.asarray(failure_mask(run.env.layout, "target"))
    key = jax.random.PRNGKey(7)
    clean = jax.jit(dead)(run.policy(0), jnp.ones_like(target), key)["return"]
    quiet = jax.jit(noisy)(run.policy(0), target, key, 0, 0.0)["return"]
    loud = jax.jit(noisy)(run.policy(0), target, key, 0, 1.0)["return"]
    np.testing.assert_allclose(quiet, clean, rtol=1e-6)
    assert not np.allclose(loud, clean, atol=1e-3)
    # What the policy sees: noise only on the failed sensor, and a mask that says nothing.
    obs = jnp.arange(6.0).reshape(2, 3)
    seen, mask = evaluation.corrupt(obs, jnp.broadcast_to(target, (2, 3)), jnp.array([True, False]),
                                    run.env.layout, "noisy", 0.5, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(mask, 1.0)
    np.testing.assert_array_equal(seen[:, 1:], obs[:, 1:])
    assert seen[0, 0] != obs[0, 0] and seen[1, 0] == obs[1, 0]  # episode 1 has not failed yet
    seen, mask = evaluation.corrupt(obs, jnp.broadcast_to(target, (2, 3)), jnp.array([True, False]),
                                    run.env.layout, "dead")
    np.testing.assert_array_equal(seen[:, 0], [0.0, 3.0])
    np.testing.assert_array_equal(mask[:, 0], [0.0, 1.0])
    seen_nan, _ = evaluation.corrupt(obs.at[0, 0].set(jnp.nan), jnp.broadcast_to(target, (2, 3)),
                                     jnp.array([True, False]), run.env.layout, "dead")
    np.testing.assert_array_equal(seen_nan, seen)  # a dead sensor reading NaN is zeroed too


def test_noisy_mid_episode_cli_tags_its_files(probe_run):
    assert eval_cli.main(["--run", probe_run, "--fail", "target", "--episodes", "4", "--seeds", "1",
                          "--mode", "noisy", "--noise-std", "0.5", "--fail-at-step", "random"]) == 0
    data = json.load(open(os.path.join(probe_run, "eval_target_noisy0.5_trandom.json")))
    assert data["settings"]["fail_at_step"] == "random" and data["settings"]["mode"] == "noisy"


def test_clear_errors_for_another_env_network_or_sensor(probe_run, tmp_path):
    with pytest.raises(CheckpointError, match="trained on 'probe-reach', not 'walker-walk'"):
        fe.load_run(probe_run, env="walker-walk")
    with pytest.raises(SystemExit, match="trained on 'probe-reach', not 'walker-walk'"):
        eval_cli.main(["--run", probe_run, "--env", "walker-walk"])
    with pytest.raises(SystemExit, match="unknown failable sensor 'left_shin'.*position_copy"):
        eval_cli.main(["--run", probe_run, "--fail", "none;left_shin"])
    with pytest.raises(UnknownNameError, match="target, position, position_copy"):
        fe.parse_failures(envs.layout("probe-reach"), "each;knee")
    other = str(tmp_path / "other")  # the same checkpoints, a config.json with a wider encoder
    shutil.copytree(probe_run, other)
    cfg = json.load(open(os.path.join(other, "config.json")))
    cfg["algo_config"]["encoder"]["d_model"] = 32
    json.dump(cfg, open(os.path.join(other, "config.json"), "w"))
    with pytest.raises(CheckpointError, match="encoder.d_model: checkpoint 16, config.json 32"):
        fe.load_run(other)
    cfg["env"] = "walker-walk"  # checkpoints of one env under a config of another
    cfg["algo_config"]["encoder"]["d_model"] = 16
    json.dump(cfg, open(os.path.join(other, "config.json"), "w"))
    with pytest.raises(CheckpointError, match="env='probe-reach'"):
        fe.load_run(other)


def test_env_config_scores_a_run_in_another_env_config(probe_run, tmp_path):
    """--env-config default / --env-set: the same policy in the env's default config (or with a
    field changed); the result says which overrides it ran under and carries its own tag."""
    wide = str(tmp_path / "wide")  # the same checkpoints, as if trained with step_size 0.5
    shutil.copytree(probe_run, wide)
    cfg = json.load(open(os.path.join(wide, "config.json")))
    cfg["env_overrides"] = {"step_size": 0.5}
    json.dump(cfg, open(os.path.join(wide, "config.json"), "w"))

    def returns(run, *flags):
        out = str(tmp_path / f"out{len(os.listdir(tmp_path))}")
        assert eval_cli.main(["--run", run, "--fail", "none;target", "--episodes", "4", "--seeds", "1",
                              "--out-dir", out, *flags]) == 0
        (name,) = [f for f in os.listdir(out) if f.endswith(".json")]
        data = json.load(open(os.path.join(out, name)))
        md = open(os.path.join(out, name[:-5] + ".md")).read()
        assert f"- env_overrides: `{json.dumps(data['env_overrides'])}`" in md
        assert f"- env_config: `{'default' if '--env-config' in flags else 'run'}`" in md
        returns.last_title = data["title"]
        return name, data["env_overrides"], np.asarray(data["returns"])

    name, used, plain = returns(probe_run)
    assert name == "eval_none_target.json" and used == {}
    name, used, own = returns(wide)
    assert used == {"step_size": 0.5} and name == "eval_none_target.json"
    assert not np.allclose(own, plain)  # twice the step size moves the probe differently
    name, used, default = returns(wide, "--env-config", "default")
    assert name == "eval_none_target-envdefault.json" and used == {}
    assert returns.last_title.endswith("(dead, env defaults)")
    np.testing.assert_allclose(default, plain, rtol=1e-6)
    name, used, set_back = returns(wide, "--env-set", "step_size=0.25")
    assert name == "eval_none_target-envset.json" and used == {"step_size": 0.25}
    assert returns.last_title.endswith("(dead, env set step_size=0.25)")
    np.testing.assert_allclose(set_back, plain, rtol=1e-6)
    assert fe.load_run(wide, env_overrides={}).env.config.step_size == 0.25
    with pytest.raises(SystemExit, match="unknown field 'legs' of ProbeConfig"):
        eval_cli.main(["--run", wide, "--env-set", "legs=2"])


def test_env_config_refuses_an_env_whose_observation_the_policy_cannot_read():
    kept = "benchmarks/policies/ppo-cassie-turn"  # in the tree: a Cassie policy observing (vx, yaw_rate)
    run = fe.load_run(kept, env_overrides=envs.parse_env_sets("cassie", ["reward.yaw_rate_scale=0.1"]))
    assert run.env.config.reward.yaw_rate_scale == 0.1 and run.spec.env_overrides["reward"].yaw_rate_scale == 0.1
    with pytest.raises(CheckpointError, match="observes sensors \\['command'\\] otherwise than .*\\(40 numbers, trained on 39\\): its policy cannot"):
        fe.load_run(kept, env_overrides={"commands": ("vx", "vy", "yaw_rate")})



def test_stage_evaluates_a_cassie_run_under_a_robustness_stage_of_the_paper(tmp_path):
    """--stage N: the --env-set items of Cassie's stage N on top of the run's own env, every stage
    field given (so --stage 0 is nominal dynamics for a run trained under stage 2)."""
    run = str(tmp_path / "stage2")
    os.makedirs(run)
    cfg = json.load(open("benchmarks/policies/ppo-cassie-turn/config.json"))
    cfg["env_overrides"] = {**cfg["env_overrides"], "randomize": True, "push_force": 30.0}
    json.dump(cfg, open(os.path.join(run, "config.json"), "w"))
    over = lambda *flags: eval_cli._env_overrides(eval_cli._parser().parse_args(["--run", run, *flags]))  # noqa: E731
    assert over() is None  # the run's own
    for flags, randomize, push in ((("--stage", "0"), False, 0.0), (("--stage", "1"), True, 0.0),
                                   (("--stage", "2"), True, 30.0),
                                   (("--stage", "2", "--env-set", "push_force=5"), True, 5.0)):
        got = over(*flags)
        assert (got["randomize"], got["push_force"]) == (randomize, push), flags
        assert got["reward"] == envs.named_configs("cassie", "reward")["turning"]  # the run's reward kept
    with pytest.raises(ValueError, match="unknown Cassie stage 3; valid: 0, 1, 2"):
        over("--stage", "3")

def test_bad_flags_and_paths_say_what_is_wrong(probe_run, tmp_path):
    with pytest.raises(SystemExit, match="is not a run directory"):
        eval_cli.main(["--run", str(tmp_path / "missing")])
    with pytest.raises(SystemExit, match="--stage N is Cassie's .*'probe-reach' has no stages"):
        eval_cli.main(["--run", probe_run, "--stage", "1", "--episodes", "2"])
    with pytest.raises(SystemExit, match="--fail-at-step must be >= 0 or 'random', got '-1'"):
        eval_cli.main(["--run", probe_run, "--fail-at-step", "-1"])
    with pytest.raises(SystemExit, match="policy seed 3 out of range: the run trained 1"):
        eval_cli.main(["--run", probe_run, "--policy-seed", "3", "--episodes", "2"])
    with pytest.raises(SystemExit, match="no checkpoint at step 999"):
        eval_cli.main(["--run", probe_run, "--checkpoint-step", "999", "--episodes", "2"])
    a_file = str(tmp_path / "a_file")
    open(a_file, "w").write("x")
    for flags, message in ((["--out-dir", a_file], "--out-dir .* is a file"),
                           (["--impute", "learned", "--imputer", a_file], "--imputer .* is a file"),
                           (["--episodes", "0"], "--episodes and --seeds must be >= 1"),
                           (["--seeds", "0"], "--episodes and --seeds must be >= 1"),
                           (["--mode", "noisy", "--noise-std", "nan"], "--noise-std must be a finite"),
                           (["--noise-std", "-1"], "--noise-std must be a finite"),
                           (["--episode-length", "0"], "--episode-length must be >= 1"),
                           (["--episode-length", "400"], "longer than the env's episodes \\(20"),
                           (["--fail-at-step", "20"], "at or past the end of the 20-step episodes"),
                           (["--episode-length", "10", "--fail-at-step", "10"], "10-step episodes")):
        with pytest.raises(SystemExit, match=message):
            eval_cli.main(["--run", probe_run, "--fail", "target"] + flags)


def test_an_eval_of_the_same_tag_keeps_the_earlier_one(probe_run, tmp_path, capsys):
    out = str(tmp_path / "out")
    common = ["--run", probe_run, "--fail", "target", "--seeds", "1", "--out-dir", out]
    assert eval_cli.main(common + ["--episodes", "4"]) == 0
    first = json.load(open(os.path.join(out, "eval_target.json")))
    capsys.readouterr()
    assert eval_cli.main(common + ["--episodes", "2"]) == 0
    assert "an earlier eval with tag 'target' was moved to" in capsys.readouterr().err
    assert json.load(open(os.path.join(out, "eval_target.json")))["settings"]["episodes"] == 2
    (kept,) = os.listdir(os.path.join(out, "eval_history"))
    kept = os.path.join(out, "eval_history", kept)
    assert sorted(os.listdir(kept)) == ["eval_target.json", "eval_target.md", "eval_target.png"]
    assert json.load(open(os.path.join(kept, "eval_target.json"))) == first
    assert not [f for f in os.listdir(out) if ".tmp" in f]


def test_learned_imputation_cli_caches_the_imputer_and_refuses_a_mismatch(probe_run, tmp_path, capsys):
    run = str(tmp_path / "run")  # a copy: the cache is written into the run directory
    shutil.copytree(probe_run, run)
    cli = ["--run", run, "--fail", "none;target", "--episodes", "4", "--seeds", "1", "--impute", "learned",
           "--imputer-episodes", "16", "--imputer-epochs", "2", "--imputer-history", "3"]
    assert eval_cli.main(cli) == 0
    first = json.load(open(os.path.join(run, "eval_none_target_impute-mlp-h3.json")))
    assert first["impute"]["arch"] == "mlp" and first["impute"]["history"] == 3
    cache = os.path.join(run, "imputer_mlp-h3")
    meta = json.load(open(os.path.join(cache, "imputer.json")))["meta"]
    assert meta["data_run_abs"] == os.path.abspath(run) and meta["episodes"] == 16
    capsys.readouterr()
    assert eval_cli.main(cli) == 0  # the same request: the cached imputer, the same returns
    assert f"imputer: loaded {cache}" in capsys.readouterr().err
    again = json.load(open(os.path.join(run, "eval_none_target_impute-mlp-h3.json")))
    assert again["returns"] == first["returns"]
    # Figure 8's curve counts steps after the failure: all of the episode when the sensors fail
    # at its start, the 15 steps left when they fail at step 5
    steps = 20  # the probe's episodes, in agent steps
    curve0 = first["imputation_curves"]["target"]
    assert len(curve0["mse"]) == steps and curve0["episodes"] == [4.0] * steps
    assert eval_cli.main(cli + ["--fail-at-step", "5", "--tag", "at5"]) == 0
    curve5 = json.load(open(os.path.join(run, "eval_at5.json")))["imputation_curves"]["target"]
    assert len(curve5["mse"]) == len(curve5["alive"]) == steps - 5 and curve5["episodes"] == [4.0] * (steps - 5)
    assert curve5["mse"] != curve0["mse"][:steps - 5]
    # under noisy sensors the mask says nothing failed: no curve, and a note says why
    assert eval_cli.main(cli + ["--mode", "noisy", "--tag", "noisy"]) == 0
    noisy = json.load(open(os.path.join(run, "eval_noisy.json")))
    assert "imputation_curves" not in noisy and any("--mode noisy" in n for n in noisy["notes"])
    # another request must not be served from this cache
    with pytest.raises(SystemExit, match=r"episodes: asked 8, it has 16"):
        eval_cli.main(cli[:-5] + ["8"] + cli[-4:])
    with pytest.raises(SystemExit, match=r"arch: asked 'lstm', it has 'mlp'"):
        eval_cli.main(cli + ["--imputer", cache, "--imputer-arch", "lstm"])
    # data from another run with the same name gets its own cache
    other = str(tmp_path / "elsewhere" / "run")
    shutil.copytree(probe_run, other)
    assert eval_cli.main(cli + ["--imputer-data", other]) == 0
    caches = sorted(d for d in os.listdir(run) if d.startswith("imputer_mlp-h3-data-run-"))
    assert len(caches) == 1


def test_the_default_run_is_the_latest_one(tmp_path):
    root = str(tmp_path / "runs")
    with pytest.raises(FileNotFoundError, match="no runs directory"):
        runlog.latest_run_dir(root)
    os.makedirs(os.path.join(root, "not-a-run"))
    with pytest.raises(FileNotFoundError, match="no run in"):
        runlog.latest_run_dir(root)
    for name, mtime in (("new", 2_000_000_000), ("old", 1_000_000_000)):
        os.makedirs(os.path.join(root, name))
        path = os.path.join(root, name, "config.json")
        open(path, "w").write("{}")
        os.utime(path, (mtime, mtime))
    assert runlog.latest_run_dir(root) == os.path.join(root, "new")


def test_video_is_skipped_with_a_reason_where_nothing_renders(probe_run, capsys):
    assert eval_cli.main(["--run", probe_run, "--fail", "target", "--episodes", "2", "--seeds", "1",
                          "--video", os.path.join(probe_run, "v.mp4")]) == 0
    assert "video skipped: probe-reach has no MuJoCo model" in capsys.readouterr().err


def test_a_sweep_batched_over_failures_equals_the_vmapped_one(loaded):
    run, evaluate, _ = loaded
    masks = jnp.asarray(np.stack([m for _, m in fe.parse_failures(run.env.layout, "none;each")]))
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    whole = evaluation.make_sweep(evaluate)(run.policy(0), masks, keys)
    assert masks.shape[0] % 3 != 0  # so that batches of 3 leave lax.map a remainder
    for per_batch in (1, 3):
        batched = evaluation.make_sweep(evaluate, per_batch)(run.policy(0), masks, keys)
        for k in whole:
            np.testing.assert_allclose(np.asarray(batched[k]), np.asarray(whole[k]), rtol=1e-6, atol=1e-6)


def test_cpu_masks_per_batch_keeps_a_cassie_sweep_within_its_world_limit():
    assert evaluation.cpu_world_limit("cassie", backend="cpu") == 48
    assert evaluation.cpu_world_limit("cassie", backend="gpu") is None
    assert evaluation.cpu_world_limit("walker-walk", backend="cpu") is None
    assert evaluation.cpu_masks_per_batch("walker-walk", 1000, backend="cpu") is None
    assert evaluation.cpu_masks_per_batch("cassie", 1000, backend="gpu") is None
    assert evaluation.cpu_masks_per_batch("cassie", 30, backend="cpu") == 1
    assert evaluation.cpu_masks_per_batch("cassie", 8, backend="cpu") == 6
    with pytest.raises(ValueError, match="seeds x episodes <= 48"):
        evaluation.cpu_masks_per_batch("cassie", 49, backend="cpu")


def test_commandability_adapter_vmaps_the_cassie_tests(loaded, monkeypatch):
    """envs/cassie_eval.py's contract, stubbed on the probe: time to reach 0.5 along +x."""
    run, _, _ = loaded

    asked = []

    def make_commandability(env, act_fn, test, max_seconds=None, init_carry=None, **options):
        asked.append(options)

        def trial(params, mask, key):
            state = env.reset(key)

            def body(c, t):
                st, carry, done_t = c
                action, carry = act_fn(params, st.obs[None], mask[None], carry, (t == 0)[None], key)
                st = env.step(st, action[0])
                hit = (st.info["x"] > 0.5) & ~jnp.isfinite(done_t)
                return (st, carry, jnp.where(hit, t + 1.0, done_t)), None

            (st, _, done_t), _ = jax.lax.scan(body, (state, init_carry(params), jnp.inf), jnp.arange(20))
            ok = jnp.isfinite(done_t)
            return dict(time_s=jnp.where(ok, done_t, 20.0), success=ok, fell=jnp.zeros((), bool),
                        completed=ok, progress=st.info["x"], max_drift_m=jnp.abs(st.info["x"]))

        return trial

    fake = type(sys)("envs.cassie_eval")
    fake.make_commandability, fake.TESTS = make_commandability, {"forward": None}
    monkeypatch.setitem(sys.modules, "envs.cassie_eval", fake)
    monkeypatch.setattr(envs, "cassie_eval", fake, raising=False)
    cassie_like = dataclasses.replace(run, spec=dataclasses.replace(run.spec, env="cassie"))
    failures = fe.parse_failures(run.env.layout, "none;target")
    res, note = fe.commandability(cassie_like, failures, fe.EvalSettings(seeds=4))
    assert note == "ok" and set(res["forward"]) == {"none", "target"} and asked[-1] == {}
    fe.commandability(cassie_like, failures, fe.EvalSettings(seeds=2, command_trials="perturbed"))
    assert asked[-1] == {"perturb": True}  # --command-trials perturbed reaches the trials
    assert fe.report_tag("each", fe.EvalSettings(command_trials="perturbed")) == "each_cmd-perturbed"
    with pytest.raises(ValueError, match="--command-trials must be one of fixed, perturbed, got 'random'"):
        fe.EvalSettings(command_trials="random")
    for c in res["forward"].values():
        assert c["trials"] == 4 and 0.0 <= c["success_rate"] <= 1.0
        assert c["time_mean"] is None or 0 < c["time_mean"] <= 20
        assert c["completed_rate"] == c["success_rate"] and np.isfinite(c["progress_mean"])
    table = fe.commandability_table(res)
    assert "forward (s)" in table and "| target |" in table
    # batched over failures (the CPU limit on vmapped Cassie worlds, here 4 = one row of 4
    # seeds at a time): the same trials. Counts and rates exactly; the float means to float32
    # rounding, as the batched sweep (a clean-clone CI of 2026-12-22 saw max_drift_m_mean
    # 0.54294437 batched against 0.54294443 vmapped: other shapes, other rounding)
    monkeypatch.setitem(evaluation.CPU_MAX_WORLDS, "cassie", 4)
    assert evaluation.cpu_masks_per_batch("cassie", 4) == 1
    batched = fe.commandability(cassie_like, failures, fe.EvalSettings(seeds=4))[0]
    assert batched.keys() == res.keys()
    for test, rows in res.items():
        assert batched[test].keys() == rows.keys()
        for name, cell in rows.items():
            got = batched[test][name]
            assert got.keys() == cell.keys()
            for field, want in cell.items():
                if field in ("time_mean", "time_std", "progress_mean", "max_drift_m_mean") and want is not None:
                    np.testing.assert_allclose(got[field], want, rtol=1e-6, atol=1e-6, err_msg=field)
                else:  # the rates, the trial count, and a None time (no trial succeeded)
                    assert got[field] == want, (test, name, field)
    assert fe.commandability(run, failures, fe.EvalSettings())[0] is None  # not cassie
    # a test whose command the env does not observe is skipped, and the note says why
    fake.TESTS = {"forward": None, "turn": None}
    fake.unobserved_command = lambda env, test: "needs yaw_rate" if test == "turn" else None
    res, note = fe.commandability(cassie_like, failures, fe.EvalSettings(seeds=2))
    assert set(res) == {"forward"} and note == "turn test skipped: needs yaw_rate"
    fake.TESTS = {"turn": None}
    assert fe.commandability(cassie_like, failures, fe.EvalSettings()) == (
        None, "turn test skipped: needs yaw_rate")


def test_failure_tables_script_on_a_tiny_run(probe_run, tmp_path):
    from benchmarks import failure_tables

    out = str(tmp_path / "tables")
    assert failure_tables.main(["--out", out, "--episodes", "4", "--seeds", "2",
                                "--entry", f"RME={probe_run}",
                                "--entry", f"Imputed={probe_run},impute=mlp:3",
                                "--imputer-epochs", "2", "--imputer-episodes", "10"]) == 0
    md = open(os.path.join(out, "failure_tables.md")).read()
    assert "| RME |" in md and "| Imputed |" in md and "Figure 8" in md
    saved = json.load(open(os.path.join(out, "failure_tables.json")))
    assert [e["machine"]["jax"] for e in saved] == [jax.__version__] * 2
    for f in ("fig3_probe-reach.png", "fig8_probe-reach.png", "failure_tables.json"):
        assert os.path.getsize(os.path.join(out, f)) > 0
    assert os.path.isfile(os.path.join(probe_run, "imputer_mlp-h3", "imputer.json"))  # cached
    # best=1 picks the run's best export; this run never evaluated during training, so has none
    assert failure_tables.parse_entry(f"B={probe_run},best=1")["best"] is True
    with pytest.raises(SystemExit, match="best takes 0 or 1"):
        failure_tables.parse_entry(f"B={probe_run},best=yes")
    with pytest.raises(SystemExit, match="no best export"):
        failure_tables.main(["--out", out, "--entry", f"B={probe_run},best=1"])
    with pytest.raises(fe.CheckpointError, match="no best export"):  # the loader's own check
        fe.load_run(probe_run, best=True)
    with pytest.raises(SystemExit, match="a label may not contain '='"):  # "H=50" in a label
        failure_tables.main(["--out", out, "--entry", f"Imputed H=50={probe_run}"])
    with pytest.raises(SystemExit) as plain:  # a missing run without '=': no such hint
        failure_tables.main(["--out", out, "--entry", f"B={tmp_path}/nothing"])
    assert "not a run directory" in str(plain.value) and "label" not in str(plain.value)



def test_failure_tables_lr_option_trains_its_own_imputer(probe_run, tmp_path):
    from benchmarks import failure_tables
    from rme_jax import imputation as imp

    assert failure_tables.parse_entry(f"B={probe_run},impute=mlp:3,lr=1e-4/5e-5")["lr"] == (1e-4, 5e-5)
    with pytest.raises(SystemExit, match="separated by '/'"):
        failure_tables.parse_entry(f"B={probe_run},impute=mlp:3,lr=fast")
    with pytest.raises(SystemExit, match="lr applies to a learned imputer"):
        failure_tables.parse_entry(f"B={probe_run},lr=1e-4")
    run = str(tmp_path / "run")  # a copy: caches are written into the run directory
    shutil.copytree(probe_run, run, ignore=shutil.ignore_patterns("imputer_*"))
    assert failure_tables.main(["--out", str(tmp_path / "tables"), "--episodes", "2", "--seeds", "1",
                                "--entry", f"LR={run},impute=mlp:3,lr=1e-4",
                                "--imputer-epochs", "2", "--imputer-episodes", "10"]) == 0
    cache = os.path.join(run, "imputer_mlp-h3-lr0.0001")  # not the default grid's cache name
    saved = json.load(open(os.path.join(cache, "imputer.json")))
    assert saved["config"]["learning_rates"] == [1e-4] and list(saved["fit"]["val_loss"]) == ["0.0001"]
    # a cache found under the default grid's name but trained on another grid is refused
    shutil.copytree(cache, os.path.join(run, "imputer_mlp-h3"))
    loaded = fe.load_run(run)
    with pytest.raises(imp.ImputerError, match="learning_rates: asked"):
        fe.learned_imputer(loaded, imp.parse_imputer("mlp:3", epochs=2), None, None, 10, 0,
                           log=lambda m: None)


def test_failure_tables_checks_every_entry_before_evaluating_any(probe_run, tmp_path, monkeypatch):
    from benchmarks import failure_tables

    def must_not_run(*a, **k):
        raise AssertionError("an entry was evaluated before the bad one was seen")

    monkeypatch.setattr(failure_tables, "evaluate_entry", must_not_run)
    out = str(tmp_path / "tables")
    # a comma in a label splits it into an unknown option
    with pytest.raises(SystemExit, match="unknown entry option '3 steps\\)'.*may not contain ','"):
        failure_tables.main(["--out", out, "--entry", f"A={probe_run}",
                             "--entry", f"B (MLP, 3 steps)={probe_run},impute=mlp:3"])
    with pytest.raises(SystemExit, match="data .* is not a run directory"):
        failure_tables.main(["--out", out, "--entry", f"A={probe_run}",
                             "--entry", f"B={probe_run},impute=mlp:3,data={tmp_path}/nope"])
    with pytest.raises(SystemExit, match="run .* is not a run directory"):
        failure_tables.main(["--out", out, "--entry", f"A={probe_run}", "--entry", f"B={tmp_path}"])


def test_failure_tables_keeps_finished_entries_and_resumes(probe_run, loaded, tmp_path, monkeypatch):
    from benchmarks import failure_tables

    calls = []

    def fake_evaluate(entry, args, log=print):  # the evaluation itself is tested above
        calls.append(entry["label"])
        if entry["label"] == "B" and calls.count("B") == 1:
            raise KeyboardInterrupt  # the table is cut off during its second entry
        v = {"A": 10.0, "B": 20.0}[entry["label"]] + args.episodes
        return {"label": entry["label"], "run": entry["run"], "env": "probe-reach",
                "checkpoint_step": fe.checkpoint_step(entry["run"]),
                "rows": [{"failure": "none", "return_mean": np.float32(v)}],
                "summary": {"no_failure": v, "min": v, "max": v, "mean": v,
                            "min_sensor": "x", "max_sensor": "x"}}

    monkeypatch.setattr(failure_tables, "evaluate_entry", fake_evaluate)
    out = str(tmp_path / "tables")
    argv = ["--out", out, "--episodes", "4", "--entry", f"A={probe_run}", "--entry", f"B={probe_run}"]
    with pytest.raises(KeyboardInterrupt):
        failure_tables.main(argv)
    assert calls == ["A", "B"] and len(os.listdir(os.path.join(out, "entries"))) == 1  # A kept
    assert failure_tables.main(argv + ["--resume"]) == 0
    assert calls == ["A", "B", "B"]  # A reused, B computed
    saved = json.load(open(os.path.join(out, "failure_tables.json")))
    assert [(r["label"], r["summary"]["mean"]) for r in saved] == [("A", 14.0), ("B", 24.0)]
    # an unreadable saved result is computed again, not an error
    for name in os.listdir(os.path.join(out, "entries")):
        with open(os.path.join(out, "entries", name), "w") as f:
            f.write("{not json")
    assert failure_tables.main(argv + ["--resume"]) == 0 and calls[3:] == ["A", "B"]
    del calls[3:]
    # other settings are other results: recomputed, as is everything without --resume
    argv[argv.index("--episodes") + 1] = "5"
    assert failure_tables.main(argv + ["--resume"]) == 0 and calls[3:] == ["A", "B"]
    assert failure_tables.main(argv) == 0 and calls[5:] == ["A", "B"]
    # the key holds the step fe.load_run evaluates (one helper chooses it for both)
    assert fe.checkpoint_step(probe_run) == loaded[0].step


def test_agent_export_matches_the_full_checkpoint_and_suffices_alone(probe_run, loaded, tmp_path):
    run, _, _ = loaded
    assert os.path.isdir(os.path.join(probe_run, driver.AGENT_DIR))
    assert Checkpointer(os.path.join(probe_run, driver.AGENT_DIR)).steps() == [run.step]
    # the same params through the full training checkpoint (export hidden)
    full_only = str(tmp_path / "full_only")
    shutil.copytree(probe_run, full_only, ignore=shutil.ignore_patterns(driver.AGENT_DIR))
    full = fe.load_run(full_only)
    for a, b in zip(jax.tree.leaves(run.params), jax.tree.leaves(full.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a run copied without its (large) training checkpoints still evaluates
    export_only = str(tmp_path / "export_only")
    shutil.copytree(probe_run, export_only, ignore=shutil.ignore_patterns("checkpoints"))
    alone = fe.load_run(export_only)
    assert alone.step == run.step
    for a, b in zip(jax.tree.leaves(run.params), jax.tree.leaves(alone.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # the choice load_run makes, as fe.checkpoint_step reports it, without creating anything
    # a run kept to be resumed elsewhere (config.json and its portable export) evaluates too
    portable_only = str(tmp_path / "portable_only")
    shutil.copytree(probe_run, portable_only, ignore=shutil.ignore_patterns("checkpoints", driver.AGENT_DIR))
    assert os.listdir(os.path.join(portable_only, driver.PORTABLE_DIR))
    ported = fe.load_run(portable_only)
    assert ported.step == run.step
    for a, b in zip(jax.tree.leaves(run.params), jax.tree.leaves(ported.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for d, want_kind in ((probe_run, "export"), (full_only, "full"), (export_only, "export"),
                         (portable_only, "portable")):
        ckpt, kind = fe.choose_checkpoint(d)
        assert kind == want_kind and fe.checkpoint_step(d) == run.step
        assert os.path.isdir(os.path.join(d, "checkpoints")) == (d not in (export_only, portable_only))
        assert not os.path.exists(os.path.join(d, driver.AGENT_DIR)) or d != full_only
    with pytest.raises(CheckpointError, match="no checkpoint at step 12345"):
        fe.checkpoint_step(probe_run, step=12345)
    with pytest.raises(CheckpointError, match=r"no checkpoint in .*portable export holds steps \[\d+\], not 12345"):
        fe.load_run(portable_only, step=12345)
    bare = str(tmp_path / "bare")
    shutil.copytree(probe_run, bare, ignore=shutil.ignore_patterns("checkpoints", driver.AGENT_DIR,
                                                                   driver.PORTABLE_DIR))
    with pytest.raises(CheckpointError, match="no checkpoint in"):
        fe.load_run(bare)
    with pytest.raises(CheckpointError, match="no best export"):
        fe.checkpoint_step(bare, best=True)
    assert sorted(os.listdir(bare)) == sorted(set(os.listdir(probe_run))
                                              - {"checkpoints", driver.AGENT_DIR, driver.PORTABLE_DIR})


def test_seed_table_joins_seeds_with_hand_worked_mean_and_std(tmp_path):
    from benchmarks import seed_table

    def entry(label, run, none, torso, leg):
        per = {"none": none, "torso": torso, "leg": leg}
        mean = (torso + leg) / 2
        worst = min(("torso", torso), ("leg", leg), key=lambda t: t[1])
        return {"label": label, "run": run, "env": "walker-walk",
                "summary": {"no_failure": none, "per_failure": per, "mean": mean, "min": worst[1],
                            "min_sensor": worst[0], "retention": mean / none}}

    a, b = str(tmp_path / "a.json"), str(tmp_path / "b.json")
    json.dump([entry("M", "r0", 100.0, 20.0, 80.0)], open(a, "w"))
    json.dump([entry("M (seed 1)", "r1", 200.0, 150.0, 50.0), entry("other", "x", 1.0, 1.0, 1.0)], open(b, "w"))
    out = str(tmp_path / "t")
    assert seed_table.main(["--out", out, "--method", "M", f"{a}:M", f"{b}:M (seed 1)"]) == 0
    (row,) = json.load(open(out + ".json"))
    # seed means 50 and 100: mean 75, std (ddof 1) sqrt(((50-75)^2 + (100-75)^2) / 1) = 35.355
    assert row["seeds"] == 2 and row["mean"] == pytest.approx(75.0)
    assert row["mean_std"] == pytest.approx(35.3553, abs=1e-3)
    assert row["no_failure"] == pytest.approx(150.0) and row["min"] == pytest.approx(35.0)  # (20 + 50) / 2
    assert row["retention"] == pytest.approx(0.5)  # 50/100 and 100/200
    assert row["per_failure"] == {"leg": pytest.approx(65.0), "none": pytest.approx(150.0), "torso": pytest.approx(85.0)}
    md = open(out + ".md").read()
    assert "75.0 ± 35.4" in md and "torso, leg" in md and "50.0 / 100.0" in md
    with pytest.raises(SystemExit, match="no entry labelled"):
        seed_table.main(["--out", out, "--method", "M", f"{a}:nope"])
    with pytest.raises(SystemExit, match="no such file"):
        seed_table.main(["--out", out, "--method", "M", f"{tmp_path}/missing.json:M"])
    with pytest.raises(SystemExit, match="FILE.json:ENTRY_LABEL"):
        seed_table.main(["--out", out, "--method", "M", "nocolon"])
    with pytest.raises(SystemExit, match="expected LABEL"):
        seed_table.main(["--out", out, "--method", "M"])
    json.dump([entry("M", "r0", 1.0, 1.0, 1.0), entry("M", "r9", 2.0, 2.0, 2.0)], open(b, "w"))
    with pytest.raises(SystemExit, match="2 entries are labelled 'M'"):
        seed_table.main(["--out", out, "--method", "M", f"{a}:M", f"{b}:M"])
    bad = entry("M", "r2", 1.0, 1.0, 1.0)
    del bad["summary"]["per_failure"]["leg"]
    json.dump([bad], open(b, "w"))
    with pytest.raises(SystemExit, match="different envs or failures"):
        seed_table.main(["--out", out, "--method", "M", f"{a}:M", f"{b}:M"])
