"""Evaluation under sensor failure, as pure compiled programs.

``make_evaluator(env, agent, num_episodes)`` returns ``evaluate(params, mask, key, t_fail=0,
noise_std=0.0)``: it runs ``num_episodes`` episodes in parallel (one per env, no auto-reset) and
returns per-episode returns, lengths and whether the episode ended early (a fall). The failure
is described by traced numbers, so it can be swept under ``vmap``:

* ``mask`` [K] (or [E, K]): which sensors fail (0 = failed), as everywhere in rme_jax;
* ``t_fail`` (scalar or [E] int): the failure begins at this agent step and stays (a *failure
  schedule*); 0 = failed all episode, ``episode_length`` = never, ``RANDOM_FAIL_STEP`` = a step
  drawn uniformly from [0, episode_length) for each episode;
* ``noise_std``: only in ``mode='noisy'`` (static): the failed sensors keep reporting, with
  Gaussian noise of this std (raw observation units) added, and the policy is told nothing
  (mask = 1): an undetected corruption. In ``mode='dead'`` (default) the failed sensors read 0
  and the mask tells the policy, as in the paper.

Because ``evaluate`` is pure, a full failure sweep is one program; :func:`make_sweep` builds it:

>>> run = make_sweep(evaluate)              # jitted
>>> out = run(params, masks, keys)          # masks [F, K], keys [S, 2] -> leaves [F, S, E]

:func:`summarize` and :func:`failure_rows` turn ``[F, S, E]`` returns into the paper's
min / max / mean table and per-failure statistics; :func:`markdown_table` prints them.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

MODES = ("dead", "noisy")
RANDOM_FAIL_STEP = -1  # t_fail sentinel: fail at a uniformly random step of each episode


def corrupt(obs, mask, active, layout, mode: str = "dead", noise_std=0.0, key=None):
    """What a policy sees when the sensors failed in ``mask`` are failed where ``active``.

    Args:
      obs: [B, O] true observations; mask: [B, K] (0 = this sensor fails); active: [B] bool,
        the failure is in effect; layout: the env's SensorLayout; mode (static): 'dead' or
        'noisy'; noise_std: scalar or [B], std of the noise in 'noisy' mode; key: PRNG key
        (needed in 'noisy' mode).
    Returns:
      (obs seen [B, O], mask seen [B, K]). 'dead': failed entries zeroed, mask as failed;
      'noisy': failed entries plus N(0, noise_std^2) noise, mask all ones.
    """
    failed = jnp.where(active[:, None], mask, 1.0)
    keep = layout.expand(failed).astype(obs.dtype)
    if mode == "dead":
        return layout.zero_failed(obs, failed), failed
    if mode != "noisy":
        raise ValueError(f"unknown failure mode {mode!r}; valid: {', '.join(MODES)}")
    std = jnp.broadcast_to(jnp.asarray(noise_std, obs.dtype), obs.shape[:1])[:, None]
    noise = std * jax.random.normal(key, obs.shape, obs.dtype)
    return obs + (1.0 - keep) * noise, jnp.ones_like(mask)


def fail_steps(key, t_fail, num_episodes: int, episode_length: int):
    """Per-episode failure onsets [E] int32; ``RANDOM_FAIL_STEP`` entries are drawn uniformly."""
    t = jnp.broadcast_to(jnp.asarray(t_fail, jnp.int32), (num_episodes,))
    drawn = jax.random.randint(key, (num_episodes,), 0, episode_length)
    return jnp.where(t == RANDOM_FAIL_STEP, drawn, t)


def make_evaluator(env, agent, num_episodes: int, episode_length: int | None = None,
                   deterministic: bool = True, mode: str = "dead"):
    """Build ``evaluate(params, mask, key, t_fail=0, noise_std=0.0, env_params=None) -> dict of [E] arrays``.

    Outputs: 'return' (undiscounted, up to the end of the episode), 'length' (agent steps),
    'fell' (1 where the task ended the episode before the time limit), 'fail_step' (the onset
    used). ``mode`` and the sizes are static; mask, t_fail and noise_std are traced, and so is
    ``env_params`` (the env's ``runtime_params()``, e.g. Cassie's reward; None: the env's config,
    as constants of the program).
    """
    if mode not in MODES:
        raise ValueError(f"unknown failure mode {mode!r}; valid: {', '.join(MODES)}")
    length = int(episode_length or env.config.episode_length)
    layout = env.layout
    reset = jax.vmap(env.reset)
    step = jax.vmap(env.step)

    def evaluate(params, mask, key, t_fail=0, noise_std=0.0, env_params=None) -> dict[str, jax.Array]:
        k_reset, k_act = jax.random.split(key)  # as before schedules existed: same episodes
        k_onset = jax.random.fold_in(key, 7)
        reset_keys = jax.random.split(k_reset, num_episodes)
        state = (reset(reset_keys) if env_params is None
                 else jax.vmap(env.reset, in_axes=(0, None))(reset_keys, env_params))
        mask = jnp.broadcast_to(jnp.asarray(mask, jnp.float32),
                                (num_episodes, layout.num_droppable))
        onset = fail_steps(k_onset, t_fail, num_episodes, length)
        carry = agent.init_carry(params, num_episodes)

        def body(c, x):
            state, carry, ret, alive, length_, first = c
            k, t = x
            obs, seen_mask = corrupt(state.obs, mask, t >= onset, layout, mode, noise_std,
                                     jax.random.fold_in(k, 1))
            action, carry = agent.act(params, obs, seen_mask, carry, first, k, deterministic)
            nxt = step(state, action)
            ret = ret + alive * nxt.reward
            length_ = length_ + alive
            fell = alive * nxt.done * (1.0 - nxt.info["truncation"])
            alive = alive * (1.0 - nxt.done)
            return (nxt, carry, ret, alive, length_, jnp.zeros_like(first)), fell

        init = (state, carry, jnp.zeros(num_episodes), jnp.ones(num_episodes),
                jnp.zeros(num_episodes), jnp.ones(num_episodes, bool))
        (state, _, ret, alive, length_, _), fell = jax.lax.scan(
            body, init, (jax.random.split(k_act, length), jnp.arange(length)))
        return {"return": ret, "length": length_, "fell": fell.sum(0), "fail_step": onset}

    return evaluate


# --- sweeps ------------------------------------------------------------------------------------
def make_sweep(evaluate, masks_per_batch: int | None = None):
    """One jitted program over failures x seeds.

    Returns ``run(params, masks [F, K], keys [S, 2], t_fail=0, noise_std=0.0)`` -> dict of
    [F, S, E] arrays. ``t_fail`` and ``noise_std`` are scalars (shared) or [F] (one per
    failure row), so schedules and noise levels are rows of the same sweep (see
    :func:`failure_grid`). Use ``run.lower(...).compile()`` to time compilation separately.

    ``masks_per_batch``: vmap that many failure rows at a time and loop over the batches inside
    the same program (``jax.lax.map``), so that at most ``masks_per_batch x S x E`` worlds step
    at once; same results, for CPUs where too many vmapped worlds hang
    (:func:`cpu_masks_per_batch`). None: every row at once.
    """

    def run(params, masks, keys, t_fail=0, noise_std=0.0):
        num = masks.shape[0]
        t_fail = jnp.broadcast_to(jnp.asarray(t_fail, jnp.int32), (num,))
        noise_std = jnp.broadcast_to(jnp.asarray(noise_std, jnp.float32), (num,))
        per_seed = jax.vmap(evaluate, in_axes=(None, None, 0, None, None))
        return map_rows(lambda row: per_seed(params, row[0], keys, row[1], row[2]),
                        (masks, t_fail, noise_std), masks_per_batch)

    return jax.jit(run)


def map_rows(f, rows, per_batch: int | None = None):
    """``f`` over the leading axis of ``rows`` (a pytree): one ``jax.vmap``, or with
    ``per_batch`` a ``jax.lax.map`` of vmapped batches of that many rows (same results, fewer
    rows stepping at once)."""
    num = jax.tree_util.tree_leaves(rows)[0].shape[0]
    if per_batch is None or per_batch >= num:
        return jax.vmap(f)(rows)
    return jax.lax.map(f, rows, batch_size=per_batch)


# On a CPU, a vmapped Cassie MJX step over more than about 48 worlds can deadlock in XLA:CPU's
# batched LAPACK Cholesky (docs/cassie.md, section 5); 48 ran in every test of it.
CPU_MAX_WORLDS = {"cassie": 48}


def cpu_world_limit(env_name: str, backend: str | None = None) -> int | None:
    """The most worlds of ``env_name`` one vmapped program may hold on this backend (default: JAX's
    default backend); None where no limit applies (other envs, GPUs)."""
    return CPU_MAX_WORLDS.get(env_name) if (backend or jax.default_backend()) == "cpu" else None


def cpu_masks_per_batch(env_name: str, worlds_per_mask: int, backend: str | None = None) -> int | None:
    """Failure rows per batch that keep a CPU sweep of ``env_name`` within its safe world count
    (``worlds_per_mask`` = seeds x episodes); None where no limit applies (other envs, GPUs).

    Raises ValueError when even one row has more worlds than the limit (fewer episodes or seeds
    per call, then)."""
    limit = cpu_world_limit(env_name, backend)
    if limit is None:
        return None
    if worlds_per_mask > limit:
        raise ValueError(f"{worlds_per_mask} worlds per failure (seeds x episodes) can hang a CPU "
                         f"{env_name} sweep (more than {limit} vmapped worlds deadlock XLA:CPU; "
                         f"docs/cassie.md, section 5): use seeds x episodes <= {limit}")
    return max(1, limit // worlds_per_mask)


def sweep(evaluate, params, masks, keys, t_fail=0, noise_std=0.0):
    """All masks [F, K] x all seeds [S] in one program -> dict of [F, S, episodes] arrays."""
    return make_sweep(evaluate)(params, masks, keys, t_fail, noise_std)


def failure_grid(named_masks: Sequence[tuple[str, np.ndarray]],
                 t_fails: Sequence[int] | None = None,
                 noise_stds: Sequence[float] | None = None):
    """The product of failures x onsets x noise levels as sweep rows.

    Returns (labels [F'], masks [F', K], t_fail [F'], noise_std [F']); labels read
    'name', 'name@t=50', 'name~0.1' (or both) where a grid axis has more than one value.
    """
    t_fails = list(t_fails) if t_fails is not None else [0]
    noise_stds = list(noise_stds) if noise_stds is not None else [0.0]
    labels, rows, ts, ns = [], [], [], []
    for name, mask in named_masks:
        for t in t_fails:
            for n in noise_stds:
                label = name
                if len(t_fails) > 1:
                    label += "@t=" + ("random" if t == RANDOM_FAIL_STEP else str(t))
                if len(noise_stds) > 1:
                    label += f"~{n:g}"
                labels.append(label)
                rows.append(np.asarray(mask, np.float32))
                ts.append(t)
                ns.append(n)
    return labels, np.stack(rows), np.asarray(ts, np.int32), np.asarray(ns, np.float32)


# --- summaries ---------------------------------------------------------------------------------
def summarize(names, returns, single: Sequence[str] | None = None) -> dict[str, Any]:
    """Paper-style summary of single-failure returns [F, ...] (entry 0 may be 'none').

    Keys: per_failure (mean return), per_failure_std, and over the failures in ``single``
    (default: every name but 'none'; pass ``layout.droppable_names`` to leave combinations out):
    min / min_sensor, max / max_sensor, mean; no_failure and retention (mean / no_failure)
    where 'none' is present.
    """
    returns = [np.asarray(r) for r in returns]
    per = {n: float(np.mean(r)) for n, r in zip(names, returns)}
    out: dict[str, Any] = {"per_failure": per,
                           "per_failure_std": {n: float(np.std(r)) for n, r in zip(names, returns)}}
    failed = {n: v for n, v in per.items()
              if n != "none" and (single is None or n in set(single))}
    if failed:
        lo = min(failed, key=failed.get)
        hi = max(failed, key=failed.get)
        out.update(min=failed[lo], min_sensor=lo, max=failed[hi], max_sensor=hi,
                   mean=float(np.mean(list(failed.values()))))
    if "none" in per:
        out["no_failure"] = per["none"]
        if failed and per["none"] != 0:
            out["retention"] = out["mean"] / per["none"]
    return out


def failure_rows(names, out: dict[str, Any]) -> list[dict[str, Any]]:
    """Per-failure statistics of a sweep's output (leaves [F, S, E]) as table rows.

    return_std is over all S * E episodes, seed_std over the S per-seed means; fall_rate is the
    fraction of episodes the task ended early; relative is mean / the 'none' row's mean.
    """
    ret = np.asarray(out["return"], np.float64)
    fell = np.asarray(out["fell"], np.float64)
    length = np.asarray(out["length"], np.float64)
    base = {n: float(ret[i].mean()) for i, n in enumerate(names)}.get("none")
    rows = []
    for i, name in enumerate(names):
        r = ret[i].reshape(ret.shape[1], -1)
        rows.append({"failure": name, "return_mean": float(r.mean()), "return_std": float(r.std()),
                     "seed_std": float(r.mean(-1).std()), "fall_rate": float(fell[i].mean()),
                     "length_mean": float(length[i].mean()),
                     "relative": float(r.mean() / base) if base else None})
    return rows


def markdown_table(rows: Sequence[dict[str, Any]], cols: Sequence[str],
                   headers: Sequence[str] | None = None) -> str:
    """A GitHub-Markdown table of ``rows`` (dicts), numbers formatted to 4 significant digits."""
    headers = list(headers or cols)
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |")
    return "\n".join(lines)


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if not np.isfinite(v):
            return str(v)
        return f"{v:.1f}" if abs(v) >= 100 else f"{v:.4g}"
    return str(v)
