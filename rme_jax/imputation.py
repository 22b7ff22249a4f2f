"""Learned imputation: the paper's imputation baseline (Sec. 5.1, 8.8, 8.12).

A base policy (trained with zero imputation) is deployed with an *imputer* that predicts the
failed sensors' current values from the last H observations; the policy sees the prediction in
place of the failed entries and an all-ones mask. The data path of this file, top to bottom:

1. :func:`make_collector` -> ``collect(params, key)``: whole episodes of a trained (RME) policy
   acting under modality-dropout masks, as one jitted program; the true observations are
   recorded (:class:`Rollouts`).
2. Samples: every step t of an episode; the input window is the observations t-H+1 .. t (the
   current one included; before the episode start the first observation repeats), with the
   failed sensors zeroed in *every* step of the window, as at deployment; the target is the
   true observation at t. A failure mask is drawn per sample (the paper's modality dropout, one
   sensor, or a given set). Episodes are split 80/10/10 into train / validation / test.
3. :func:`fit_imputer`: Adam on the MSE over failed entries (in units of the training data's
   per-entry std), one run per candidate learning rate, all candidates vmapped into one
   program; each run keeps its epoch of best validation loss and the learning rate with the
   best validation loss wins; the test loss of the winner is reported.
4. :class:`ImputingAgent`: any :class:`rme_jax.algo.Agent` with its failed sensors imputed.
5. :func:`make_error_curve`: imputation error versus steps after a failure (Figure 8).

The paper trains one imputer per sensor, each on its own failure; here one network takes the
mask as an extra input and predicts every entry, so one model serves single failures and
combinations alike (``train_masks='single'`` reproduces the single-failure training data).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from rme_jax import config as config_lib
from rme_jax import masks as masks_lib
from rme_jax.config import field
from rme_jax.encoder import MLP
from rme_jax.evaluation import corrupt, fail_steps
from rme_jax.sensors import SensorLayout

IMPUTER_ARCHS = ("mlp", "lstm")
TRAIN_MASKS = ("dropout", "single")


class ImputerError(ValueError):
    """An imputer file that is missing or belongs to another environment / layout."""


@dataclasses.dataclass(frozen=True)
class ImputerConfig:
    """Imputer network and its training (defaults: the paper's Sec. 8.6)."""

    arch: str = field("mlp", "network: mlp (Dense-LayerNorm-Mish x2 + linear) | lstm")
    history: int = field(10, "observations in the input window, the current one included")
    hidden: tuple[int, ...] = field((256, 256), "hidden widths of the mlp (a linear layer follows)")
    lstm_size: int = field(128, "LSTM width of the lstm variant")
    learning_rates: tuple[float, ...] = field((1e-5, 5e-5, 1e-4), "candidates; best validation loss wins")
    epochs: int = field(200, "passes over the training split")
    batch_size: int = field(256, "samples per Adam step")
    train_masks: str = field("dropout", "failures drawn per sample: dropout (the paper's modality "
                                        "dropout) | single (one sensor)")
    dropout_p: float = field(0.5, "drop probability of the dropout masks")
    split: tuple[float, ...] = field((0.8, 0.1, 0.1), "train / validation / test fractions of episodes")

    def __post_init__(self):
        if self.arch not in IMPUTER_ARCHS:
            raise ValueError(f"unknown imputer {self.arch!r}; valid: {', '.join(IMPUTER_ARCHS)}")
        if self.train_masks not in TRAIN_MASKS:
            raise ValueError(f"unknown train_masks {self.train_masks!r}; valid: {', '.join(TRAIN_MASKS)}")
        if self.history < 1:
            raise ValueError("history must be at least 1")

    @property
    def name(self) -> str:
        """'mlp-h10'; a learning-rate grid other than the default is named too ('-lr0.0001')."""
        default = ImputerConfig.__dataclass_fields__["learning_rates"].default
        lrs = "" if tuple(self.learning_rates) == tuple(default) else \
            "-lr" + "_".join(f"{lr:g}" for lr in self.learning_rates)
        return f"{self.arch}-h{self.history}{lrs}"


# --- the network -------------------------------------------------------------------------------
class ImputerNet(nn.Module):
    """window [B, H, O] (normalised, failed entries zeroed), mask [B, K] -> prediction [B, O]."""

    cfg: ImputerConfig
    obs_size: int

    @nn.compact
    def __call__(self, window, mask):
        if self.cfg.arch == "mlp":
            x = jnp.concatenate([window.reshape(window.shape[0], -1), mask], -1)
            return MLP(self.cfg.hidden, self.obs_size)(x)
        per_step = jnp.broadcast_to(mask[:, None], window.shape[:2] + mask.shape[-1:])
        h = nn.RNN(nn.OptimizedLSTMCell(self.cfg.lstm_size))(jnp.concatenate([window, per_step], -1))
        return nn.Dense(self.obs_size)(h[:, -1])


class Imputer:
    """An imputer network plus the normalisation of its data. params = {'net', 'mean', 'std'}."""

    def __init__(self, layout: SensorLayout, cfg: ImputerConfig):
        self.layout, self.cfg = layout, cfg
        self.net = ImputerNet(cfg, layout.obs_size)

    def init(self, key, mean, std) -> dict[str, Any]:
        window = jnp.zeros((1, self.cfg.history, self.layout.obs_size))
        net = self.net.init(key, window, jnp.ones((1, self.layout.num_droppable)))
        return {"net": net, "mean": jnp.asarray(mean, jnp.float32), "std": jnp.asarray(std, jnp.float32)}

    def predict_normalized(self, params, window, mask):
        """window [B, H, O] raw, mask [B, K] -> prediction [B, O] in normalised units."""
        z = (window - params["mean"]) / params["std"]
        z = self.layout.zero_failed(z, mask[:, None, :])
        return self.net.apply(params["net"], z, mask)

    def predict(self, params, window, mask):
        """window [B, H, O] raw, mask [B, K] -> the predicted observation [B, O], raw units."""
        return self.predict_normalized(params, window, mask) * params["std"] + params["mean"]


# --- data --------------------------------------------------------------------------------------
@struct.dataclass
class Rollouts:
    obs: jax.Array  # [N, T, O] true observations the policy was about to act on
    valid: jax.Array  # [N, T] bool: step t belongs to the episode (before it ended)
    mask: jax.Array  # [N, K] the behaviour policy's mask of each episode


def make_collector(env, agent, num_episodes: int, episode_length: int | None = None,
                   dropout_p: float = 0.5, dropout: bool = True, deterministic: bool = False,
                   per_batch: int | None = None):
    """Build a pure ``collect(params, key) -> Rollouts`` of ``num_episodes`` whole episodes.

    Each episode draws a modality-dropout mask (as in training) that the policy acts under;
    actions are sampled (``deterministic=False``) as when the replay data was collected.

    ``per_batch``: at most this many episodes step at once (a ``jax.lax.map`` over groups, each
    collected as an unbatched call of that size with its own key from ``split(key, groups)``; the
    last group's surplus episodes are dropped). A CPU Cassie needs it: more than about 48 vmapped
    worlds deadlock XLA:CPU (docs/cassie.md, section 5). Without it, one group of all episodes.
    """
    if per_batch is not None and per_batch < num_episodes:
        groups = -(-num_episodes // per_batch)
        one = make_collector(env, agent, per_batch, episode_length, dropout_p, dropout, deterministic)

        def collect_batched(params, key) -> Rollouts:
            out = jax.lax.map(lambda k: one(params, k), jax.random.split(key, groups))
            return jax.tree_util.tree_map(
                lambda x: x.reshape((groups * per_batch,) + x.shape[2:])[:num_episodes], out)

        return collect_batched
    length = int(episode_length or env.config.episode_length)
    layout = env.layout
    reset, step = jax.vmap(env.reset), jax.vmap(env.step)

    def collect(params, key) -> Rollouts:
        k_reset, k_mask, k_act = jax.random.split(key, 3)
        state = reset(jax.random.split(k_reset, num_episodes))
        mask = masks_lib.maybe_sample_masks(k_mask, layout, dropout_p, num_episodes, dropout)

        def body(c, k):
            state, carry, alive, first = c
            seen, _ = masks_lib.apply_mask(state.obs, mask, layout)
            action, carry = agent.act(params, seen, mask, carry, first, k, deterministic)
            nxt = step(state, action)
            return (nxt, carry, alive * (1.0 - nxt.done), jnp.zeros_like(first)), (state.obs, alive)

        init = (state, agent.init_carry(params, num_episodes), jnp.ones(num_episodes),
                jnp.ones(num_episodes, bool))
        _, (obs, alive) = jax.lax.scan(body, init, jax.random.split(k_act, length))
        return Rollouts(obs=jnp.swapaxes(obs, 0, 1), valid=jnp.swapaxes(alive, 0, 1) > 0.5, mask=mask)

    return collect


def gather_windows(obs, idx, history: int):
    """obs [N, T, O], idx [M, 2] (episode, step) -> (windows [M, H, O], targets [M, O])."""
    t = jnp.maximum(idx[:, 1:2] - (history - 1) + jnp.arange(history), 0)
    return obs[idx[:, :1], t], obs[idx[:, 0], idx[:, 1]]


def split_samples(valid, fractions, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Episodes shuffled and split by ``fractions``; -> (episode, step) indices [M, 2] per split."""
    valid = np.asarray(valid)
    n = valid.shape[0]
    if n < len(fractions):
        raise ValueError(f"need at least {len(fractions)} episodes to split, got {n}")
    order = np.random.default_rng(seed).permutation(n)
    frac = np.asarray(fractions, np.float64) / np.sum(fractions)
    counts = [max(1, int(round(f * n))) for f in frac[1:]]  # every split gets an episode
    counts.insert(0, n - sum(counts))
    if counts[0] < 1:
        raise ValueError(f"{n} episodes are too few for the split {tuple(fractions)}")
    parts = np.split(order, np.cumsum(counts)[:-1])
    out = []
    for eps in parts:
        e, t = np.nonzero(valid[np.sort(eps)])
        out.append(np.stack([np.sort(eps)[e], t], -1).astype(np.int32))
    return tuple(out)


def mask_sampler(layout: SensorLayout, cfg: ImputerConfig, mask_set=None):
    """``sample(key, num) -> [num, K]`` failure masks for training samples."""
    if mask_set is not None:
        table = jnp.asarray(mask_set, jnp.float32)
        return lambda key, num: table[jax.random.randint(key, (num,), 0, table.shape[0])]
    if cfg.train_masks == "single":
        k = layout.num_droppable
        return lambda key, num: 1.0 - jax.nn.one_hot(jax.random.randint(key, (num,), 0, k), k)
    return lambda key, num: masks_lib.sample_training_masks(key, layout, cfg.dropout_p, num)


# --- training ----------------------------------------------------------------------------------
def imputation_loss(imputer: Imputer, net, stats, windows, targets, mask, weight=None):
    """(sum of squared normalised errors over failed entries, number of failed entries).

    windows [B, H, O], targets [B, O] raw; mask [B, K]; weight [B] (0 drops padding).
    """
    params = dict(stats, net=net)
    err = imputer.predict_normalized(params, windows, mask) - (targets - stats["mean"]) / stats["std"]
    failed = 1.0 - imputer.layout.expand(mask)
    if weight is not None:
        failed = failed * weight[:, None]
    return jnp.sum(failed * err * err), jnp.sum(failed)


def _dataset_loss(imputer, net, stats, obs, idx, mask, weight, chunk: int):
    """Mean normalised squared error over a padded split (idx [C * chunk, 2])."""

    def one(args):
        i, m, w = args
        win, tgt = gather_windows(obs, i, imputer.cfg.history)
        return imputation_loss(imputer, net, stats, win, tgt, m, w)

    resh = lambda x: x.reshape((-1, chunk) + x.shape[1:])  # noqa: E731
    sq, n = jax.lax.map(one, (resh(idx), resh(mask), resh(weight)))
    return sq.sum() / jnp.maximum(n.sum(), 1.0)


def _padded(idx, masks, chunk):
    m = idx.shape[0]
    pad = (-m) % chunk
    weight = np.concatenate([np.ones(m), np.zeros(pad)]).astype(np.float32)
    return (np.concatenate([idx, np.zeros((pad, 2), np.int32)]),
            np.concatenate([masks, np.ones((pad, masks.shape[1]), np.float32)]), weight)


@dataclasses.dataclass
class ImputerFit:
    """What :func:`fit_imputer` returns: the chosen params and the evidence for the choice."""

    params: dict[str, Any]
    learning_rate: float
    val_loss: dict[float, float]  # best validation loss per candidate learning rate
    test_loss: float  # normalised MSE over failed entries, chosen learning rate
    test_mse_per_sensor: dict[str, float]  # raw-unit MSE on the test split, that sensor failed alone
    curves: dict[str, np.ndarray]  # 'train' and 'val' loss [lr, epoch]
    num_samples: dict[str, int]

    def to_json(self) -> dict[str, Any]:
        return {"learning_rate": self.learning_rate,
                "val_loss": {str(k): v for k, v in self.val_loss.items()},
                "test_loss": self.test_loss, "test_mse_per_sensor": self.test_mse_per_sensor,
                "num_samples": self.num_samples,
                "curves": {k: v.tolist() for k, v in self.curves.items()}}


def fit_imputer(imputer: Imputer, data: Rollouts, key, mask_set=None, seed: int = 0,
                chunk: int = 1024, log=None, epochs_per_call: int = 10) -> ImputerFit:
    """Train one imputer per candidate learning rate (one vmapped program), pick by validation.

    Args:
      imputer: the network and its config. data: rollouts (:func:`make_collector`).
      key: PRNG key (initialisation, per-sample masks, minibatches; shared by every candidate,
        so they differ only in the learning rate). mask_set: optional [M, K] masks to draw
        training failures from (default: ``cfg.train_masks``). seed: the episode split.
      log: optional ``log(str)``, told the best validation loss so far after every
        ``epochs_per_call`` epochs (each such block is one compiled call; the block size changes
        the result only by float rounding: 2e-7 on the parameters in a 5-epoch check).
    """
    cfg, layout = imputer.cfg, imputer.layout
    obs = jnp.asarray(data.obs, jnp.float32)
    train_idx, val_idx, test_idx = split_samples(data.valid, cfg.split, seed)
    flat = np.asarray(data.obs)[train_idx[:, 0], train_idx[:, 1]]
    std = flat.std(0)
    stats = {"mean": jnp.asarray(flat.mean(0)), "std": jnp.asarray(np.where(std > 1e-6, std, 1.0))}
    sample_masks = mask_sampler(layout, cfg, mask_set)
    k_init, k_val, k_test, k_train = jax.random.split(key, 4)
    chunk = int(min(chunk, max(len(val_idx), len(test_idx))))
    val = _padded(val_idx, np.asarray(sample_masks(k_val, len(val_idx))), chunk)
    test = _padded(test_idx, np.asarray(sample_masks(k_test, len(test_idx))), chunk)
    net0 = imputer.init(k_init, stats["mean"], stats["std"])["net"]
    init_one, epochs_one = _candidate_trainer(imputer, stats, sample_masks, len(train_idx), chunk)
    lrs = jnp.asarray(cfg.learning_rates, jnp.float32)
    carry = jax.jit(jax.vmap(init_one, in_axes=(0, None)))(lrs, net0)
    run_epochs = jax.jit(jax.vmap(epochs_one, in_axes=(0, 0, None, None, None, None)))
    epoch_keys = jax.random.split(k_train, cfg.epochs)  # epoch e's key, whatever the blocks
    curves, t0 = [], time.time()
    for start in range(0, cfg.epochs, epochs_per_call):
        carry, curve = run_epochs(lrs, carry, obs, jnp.asarray(train_idx), val,
                                  epoch_keys[start:start + epochs_per_call])
        curves.append(jax.device_get(curve))
        if log is not None:
            done = min(start + epochs_per_call, cfg.epochs)
            best_val = ", ".join(f"{v:.4g}" for v in np.asarray(jax.device_get(carry.best_loss)))
            log(f"imputer {cfg.name}: epoch {done}/{cfg.epochs}, best validation loss per lr "
                f"[{best_val}] ({time.time() - t0:.0f} s)")
    best, best_loss = jax.device_get((carry.best, carry.best_loss))
    tl, vl = (np.concatenate([c[i] for c in curves], axis=1) for i in (0, 1))
    chosen = int(np.argmin(best_loss))
    net = jax.tree.map(lambda x: x[chosen], best)
    params = dict(stats, net=net)
    test_loss = jax.jit(lambda n, o, t: _dataset_loss(imputer, n, stats, o, *t, chunk))(net, obs, test)
    return ImputerFit(
        params=params, learning_rate=float(cfg.learning_rates[chosen]),
        val_loss={float(lr): float(v) for lr, v in zip(cfg.learning_rates, best_loss)},
        test_loss=float(test_loss),
        test_mse_per_sensor=_per_sensor_mse(imputer, params, obs, test_idx),
        curves={"train": np.asarray(tl), "val": np.asarray(vl)},
        num_samples={"train": len(train_idx), "val": len(val_idx), "test": len(test_idx)})


@struct.dataclass
class _FitCarry:
    """One learning-rate candidate's fit between epochs."""

    net: Any
    opt_state: Any
    best: Any  # the net of the lowest validation loss so far
    best_loss: jax.Array


def _candidate_trainer(imputer: Imputer, stats, sample_masks, num_train: int, chunk: int):
    """-> (``init_one(lr, net0) -> carry``, ``epochs_one(lr, carry, obs, train_idx, val, keys)
    -> (carry, (train loss [len(keys)], validation loss [len(keys)]))``): Adam, one epoch per
    key, keeping the epoch of lowest validation loss (the carry: :class:`_FitCarry`)."""
    cfg = imputer.cfg
    batch = int(min(cfg.batch_size, num_train))
    steps = num_train // batch
    value_and_grad = jax.value_and_grad(
        lambda net, w, t, m: _ratio(imputation_loss(imputer, net, stats, w, t, m)))

    def init_one(lr, net0):
        return _FitCarry(net=net0, opt_state=optax.adam(lr).init(net0), best=net0,
                         best_loss=jnp.asarray(jnp.inf))

    def epochs_one(lr, carry, obs, train_idx, val, keys):
        opt = optax.adam(lr)

        def sgd(carry, x):
            net, opt_state = carry
            idx, k = x
            win, tgt = gather_windows(obs, idx, cfg.history)
            loss, grads = value_and_grad(net, win, tgt, sample_masks(k, batch))
            updates, opt_state = opt.update(grads, opt_state, net)
            return (optax.apply_updates(net, updates), opt_state), loss

        def epoch(carry, k):
            k_perm, k_steps = jax.random.split(k)
            order = jax.random.permutation(k_perm, num_train)[:steps * batch]
            xs = (train_idx[order].reshape(steps, batch, 2), jax.random.split(k_steps, steps))
            (net, opt_state), losses = jax.lax.scan(sgd, (carry.net, carry.opt_state), xs)
            v = _dataset_loss(imputer, net, stats, obs, *val, chunk)
            better = v < carry.best_loss
            best = jax.tree.map(lambda a, b: jnp.where(better, a, b), net, carry.best)
            return _FitCarry(net=net, opt_state=opt_state, best=best,
                             best_loss=jnp.minimum(v, carry.best_loss)), (losses.mean(), v)

        return jax.lax.scan(epoch, carry, keys)

    return init_one, epochs_one


def _ratio(sq_and_count):
    sq, n = sq_and_count
    return sq / jnp.maximum(n, 1.0)


def _per_sensor_mse(imputer: Imputer, params, obs, idx) -> dict[str, float]:
    """Raw-unit MSE of each sensor's entries on ``idx`` when that sensor alone fails."""
    layout = imputer.layout
    win, tgt = gather_windows(obs, jnp.asarray(idx), imputer.cfg.history)
    predict = jax.jit(imputer.predict)
    out = {}
    for name in layout.droppable_names:
        m = jnp.broadcast_to(jnp.asarray(masks_lib.failure_mask(layout, name)), (len(idx), layout.num_droppable))
        entries = list(layout.sensor(name).indices)
        err = (predict(params, win, m) - tgt)[:, entries]
        out[name] = float(jnp.mean(err * err))
    return out


# --- saving ------------------------------------------------------------------------------------
def save_imputer(path: str, imputer: Imputer, fit: ImputerFit, meta: dict[str, Any]) -> None:
    """A directory with params.msgpack and imputer.json (config, layout, fit evidence, meta)."""
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, "params.msgpack"), "wb") as f:
        f.write(flax.serialization.to_bytes(jax.device_get(fit.params)))
    info = {"config": config_lib.to_dict(imputer.cfg), "sensors": list(imputer.layout.names),
            "droppable": list(imputer.layout.droppable_names),
            "obs_size": imputer.layout.obs_size, "fit": fit.to_json(), "meta": meta}
    tmp = os.path.join(path, "imputer.json.tmp")
    with open(tmp, "w") as f:
        json.dump(info, f, indent=2)
    os.replace(tmp, os.path.join(path, "imputer.json"))


def load_imputer(path: str, layout: SensorLayout, env: str | None = None):
    """-> (Imputer, params, info). Raises ImputerError for another env or sensor layout."""
    info_path = os.path.join(path, "imputer.json")
    if not os.path.isfile(info_path):
        raise ImputerError(f"{path!r} is not an imputer directory (no imputer.json)")
    with open(info_path) as f:
        info = json.load(f)
    trained_env = info.get("meta", {}).get("env")
    if env is not None and trained_env is not None and trained_env != env:
        raise ImputerError(f"imputer {path!r} was trained on {trained_env!r}, not {env!r}")
    if info["obs_size"] != layout.obs_size or info["droppable"] != list(layout.droppable_names):
        raise ImputerError(f"imputer {path!r} was trained for sensors {info['droppable']} "
                           f"({info['obs_size']} entries), this env has "
                           f"{list(layout.droppable_names)} ({layout.obs_size})")
    imputer = Imputer(layout, config_lib.from_dict(ImputerConfig, info["config"]))
    like = imputer.init(jax.random.PRNGKey(0), jnp.zeros(layout.obs_size), jnp.ones(layout.obs_size))
    params_path = os.path.join(path, "params.msgpack")
    try:
        with open(params_path, "rb") as f:
            params = flax.serialization.from_bytes(like, f.read())
    except Exception as e:  # missing, truncated, or not the parameters of this config
        raise ImputerError(f"cannot read the imputer parameters {params_path!r} ({type(e).__name__}: "
                           f"{str(e)[:200]})") from e
    shapes = lambda t: [np.shape(x) for x in jax.tree.leaves(t)]  # noqa: E731
    if shapes(params) != shapes(like):
        raise ImputerError(f"the parameters in {params_path!r} do not fit the config in "
                           f"{info_path!r} (another imputer's files?)")
    return imputer, params, info


# --- deployment --------------------------------------------------------------------------------
def fill_step(imputer: Imputer, params, history, obs, mask, reset):
    """One step of imputation at deployment (and in PPO's training loop, ``ppo.Config.impute``).

    history [B, H, O]: the observations seen so far (failed entries zeroed), oldest first; obs
    [B, O] the true observation; mask [B, K]; reset [B] bool: obs starts an episode (the window
    is then filled with it). -> (new history, the observation with failed entries imputed)."""
    keep = imputer.layout.expand(mask)
    seen = imputer.layout.zero_failed(obs, mask)
    history = jnp.concatenate([history[:, 1:], seen[:, None]], axis=1)
    history = jnp.where(reset[:, None, None], jnp.broadcast_to(seen[:, None], history.shape), history)
    predicted = imputer.predict(params, history, mask)
    return history, jnp.where(keep > 0.5, obs, predicted)


def parse_imputer(spec: str, **overrides) -> ImputerConfig:
    """'ARCH:H' (e.g. 'mlp:10', 'lstm:10'; H defaults to 10) -> ImputerConfig."""
    arch, _, hist = spec.partition(":")
    try:
        history = int(hist or 10)
    except ValueError:
        raise ValueError(f"imputer {spec!r}: the history after ':' must be an integer") from None
    return ImputerConfig(arch=arch, history=history, **overrides)


@struct.dataclass
class ImputingCarry:
    policy: Any  # the base agent's carry
    history: jax.Array  # [B, H, O] observations as seen (failed entries zeroed), oldest first
    filled: jax.Array  # [B, O] what the base agent was given: imputed where failed


class ImputingAgent:
    """A base agent whose failed sensors a learned imputer fills in (rme_jax.algo.Agent).

    params = {'policy': the base agent's params, 'imputer': the imputer's}. The base agent is
    given the filled observation and an all-ones mask: it is never told a sensor failed.
    """

    def __init__(self, agent, imputer: Imputer):
        self.agent, self.imputer, self.layout = agent, imputer, imputer.layout

    def init_carry(self, params, num_envs: int) -> ImputingCarry:
        obs_size = self.layout.obs_size
        return ImputingCarry(policy=self.agent.init_carry(params["policy"], num_envs),
                             history=jnp.zeros((num_envs, self.imputer.cfg.history, obs_size)),
                             filled=jnp.zeros((num_envs, obs_size)))

    def act(self, params, obs, mask, carry: ImputingCarry, reset, key, deterministic: bool = True):
        history, filled = fill_step(self.imputer, params["imputer"], carry.history, obs, mask, reset)
        action, policy = self.agent.act(params["policy"], filled, jnp.ones_like(mask), carry.policy,
                                        reset, key, deterministic)
        return action, ImputingCarry(policy=policy, history=history, filled=filled)


def make_error_curve(env, agent: ImputingAgent, num_episodes: int,
                     episode_length: int | None = None, deterministic: bool = True):
    """Build ``curve(params, mask [K], key, t_fail=0) -> dict of [T]``: imputation error per step
    after the failure.

    The sensors failed in ``mask`` fail at agent step ``t_fail`` (an int, or
    ``evaluation.RANDOM_FAIL_STEP`` for a uniformly random step of each episode, drawn as the
    failure sweep draws it from the same key) and stay failed; before it the imputer sees them.
    Index ``s`` of every output is ``s`` steps after the episode's failure: 'mse' is the mean
    squared error over the failed entries (raw units), averaged over the episodes still running
    ``s`` steps after their failure; 'nmse' the same in units of the imputer's data std; 'alive'
    the fraction of the episodes running at their failure that still run ``s`` steps later;
    'episodes' how many episodes had ``s`` steps left in their time limit after a failure they
    were running at (0 past the end of every episode's window: the caller trims those).
    """
    length = int(episode_length or env.config.episode_length)
    layout = env.layout
    reset, step = jax.vmap(env.reset), jax.vmap(env.step)

    def curve(params, mask, key, t_fail=0):
        k_reset, k_act = jax.random.split(key)  # split as the failure sweep splits its key
        onset = fail_steps(jax.random.fold_in(key, 7), t_fail, num_episodes, length)
        state = reset(jax.random.split(k_reset, num_episodes))
        mask = jnp.broadcast_to(jnp.asarray(mask, jnp.float32), (num_episodes, layout.num_droppable))
        var = params["imputer"]["std"] ** 2
        zeros = jnp.zeros(length)

        def body(c, x):
            state, carry, alive, first, at_onset, sums = c
            k, t = x
            since = t - onset
            after = since >= 0
            obs, seen = corrupt(state.obs, mask, after, layout)  # as the sweep: present until then
            failed = 1.0 - layout.expand(seen)
            n_failed = jnp.maximum(failed.sum(-1), 1.0)
            action, carry = agent.act(params, obs, seen, carry, first, k, deterministic)
            sq = failed * (carry.filled - state.obs) ** 2
            at_onset = jnp.where(t == onset, alive, at_onset)  # running when its sensors failed
            counted = at_onset * after
            slot = jax.nn.one_hot(jnp.where(after, since, -1), length)  # [E, T]; -1: no slot
            running = alive * counted
            sums = {"mse": sums["mse"] + (running * sq.sum(-1) / n_failed) @ slot,
                    "nmse": sums["nmse"] + (running * (sq / var).sum(-1) / n_failed) @ slot,
                    "running": sums["running"] + running @ slot,
                    "episodes": sums["episodes"] + counted @ slot}
            nxt = step(state, action)
            return (nxt, carry, alive * (1.0 - nxt.done), jnp.zeros_like(first), at_onset, sums), None

        init = (state, agent.init_carry(params, num_episodes), jnp.ones(num_episodes),
                jnp.ones(num_episodes, bool), jnp.zeros(num_episodes),
                {"mse": zeros, "nmse": zeros, "running": zeros, "episodes": zeros})
        (_, _, _, _, _, sums), _ = jax.lax.scan(
            body, init, (jax.random.split(k_act, length), jnp.arange(length)))
        running = jnp.maximum(sums["running"], 1.0)
        return {"mse": sums["mse"] / running, "nmse": sums["nmse"] / running,
                "alive": sums["running"] / jnp.maximum(sums["episodes"], 1.0),
                "episodes": sums["episodes"]}

    return curve


def plot_error_curves(curves: dict[str, np.ndarray], path: str, title: str = "",
                      ylabel: str = "imputation MSE (failed entries)") -> None:
    """One line per label: error [T] versus steps after the failure (the paper's Figure 8)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for label, err in curves.items():
        ax.plot(np.arange(len(err)), np.asarray(err), label=label)
    ax.set_xlabel("time steps after the failure")
    ax.set_ylabel(ylabel)
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
