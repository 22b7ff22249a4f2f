"""Loading a trained run for evaluation: which checkpoint (the best export, the agent export or
the full training checkpoint), restored with checks against the run's config.json."""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax

from rme_jax.checkpoint import CheckpointError, Checkpointer
from rme_jax.runlog import latest_run_dir


@dataclasses.dataclass
class LoadedRun:
    run_dir: str
    spec: Any  # driver.RunSpec
    env: Any
    trainer: Any
    params: Any  # agent params stacked over the run's trained seeds [P, ...]
    step: int  # checkpoint step (training iteration)

    @property
    def agent(self):
        return self.trainer.agent

    @property
    def num_policies(self) -> int:
        return int(jax.tree.leaves(self.params)[0].shape[0])

    def policy(self, index: int = 0):
        if not 0 <= index < self.num_policies:
            raise ValueError(f"policy seed {index} out of range: the run trained {self.num_policies}")
        return jax.tree.map(lambda x: x[index], self.params)

    @property
    def label(self) -> str:
        cfg = self.spec.algo_config
        enc = getattr(getattr(cfg, "encoder", None), "kind", "?")
        drop = "" if getattr(cfg, "dropout", True) else " w/o dropout"
        impute = f" + in-loop imputer {cfg.impute}" if getattr(cfg, "impute", "") else ""
        return f"{self.spec.algo}-{enc}{drop}{impute}"


def _open_existing(directory: str, max_to_keep: int = 3) -> Checkpointer | None:
    """A Checkpointer creates its directory: open only one that exists."""
    return Checkpointer(directory, max_to_keep=max_to_keep) if os.path.isdir(directory) else None


def choose_checkpoint(run_dir: str, step: int | None = None,
                      best: bool = False) -> tuple[Checkpointer, str]:
    """Which checkpoint ``load_run`` restores: (its Checkpointer, its kind: ``"export"``,
    ``"full"`` or ``"portable"``).

    ``best``: the best export (``run_dir/best``). Otherwise the agent export (params and
    normaliser only) when it holds ``step``, or for ``step=None`` when its latest step is not
    older than the full training checkpoint's; else the training checkpoint; and where the run
    holds neither (a run kept to be resumed on another machine: config.json and its portable
    export), the portable export, the training state less its transient fields. Opens no
    directory that does not exist (nothing is created in the run); raises CheckpointError when
    there is nothing to restore.
    """
    from rme_jax import driver

    if best:
        best_dir = os.path.join(run_dir, driver.BEST_DIR)
        best_ckpt = _open_existing(best_dir, max_to_keep=1)
        steps = best_ckpt.steps() if best_ckpt is not None else []
        if not steps:
            raise CheckpointError(f"run {run_dir} has no best export ({best_dir}): it was never "
                                  f"evaluated, or predates best exports; evaluate its latest "
                                  f"checkpoint instead")
        if step is not None and step not in steps:
            raise CheckpointError(f"the best export of {run_dir} is step {steps[-1]}, not {step}")
        return best_ckpt, "export"
    train_dir = os.path.join(run_dir, "checkpoints")
    ckpt = _open_existing(train_dir)
    export = _open_existing(os.path.join(run_dir, driver.AGENT_DIR), max_to_keep=1)
    train_steps = ckpt.steps() if ckpt is not None else []
    export_steps = export.steps() if export is not None else []
    if export_steps and (step in export_steps if step is not None
                         else not train_steps or export_steps[-1] >= train_steps[-1]):
        return export, "export"
    if train_steps:
        return ckpt, "full"
    portable_steps = []
    if not export_steps:
        portable = _open_existing(os.path.join(run_dir, driver.PORTABLE_DIR), max_to_keep=1)
        portable_steps = portable.steps() if portable is not None else []
        if portable_steps and (step is None or step in portable_steps):
            return portable, "portable"
    held = [f"its {name} holds steps {steps}, not {step}"
            for name, steps in (("agent export", export_steps), ("portable export", portable_steps)) if steps]
    raise CheckpointError(f"no checkpoint in {train_dir}" + (f" ({held[0]})" if held else ""))


def checkpoint_step(run_dir: str, step: int | None = None, best: bool = False) -> int:
    """The step ``load_run(run_dir, step, best=best)`` evaluates, read without building the run."""
    ckpt, _ = choose_checkpoint(run_dir, step, best)
    return ckpt.resolve_step(step)


def load_run(run_dir: str | None = None, step: int | None = None, env: str | None = None,
             best: bool = False, env_overrides: dict | None = None) -> LoadedRun:
    """Restore the agent params of a run (default: the latest run in runs/).

    ``best``: the export of the run's best no-failure evaluation (``run_dir/best``) instead of
    the latest one (``step`` must then be None or that export's step).

    ``env_overrides``: evaluate in the env built with these overrides instead of the run's own
    (``{}``: the env's defaults), e.g. a policy fine-tuned under a reshaped reward scored under
    the default one. ``spec.env_overrides`` of the result are the ones used. The observation
    (its sensor layout) must stay the one the policy was trained on, else CheckpointError.

    Raises CheckpointError if ``env`` is given and differs from the run's, or the checkpoint was
    made by another env, algorithm or network than the run's config.json describes.
    """
    from rme_jax import driver  # driver imports this package's evaluation module

    run_dir = run_dir or latest_run_dir()
    spec = driver.load_spec(run_dir)
    if env is not None and env != spec.env:
        raise CheckpointError(f"run {run_dir} was trained on {spec.env!r}, not {env!r}; "
                              f"evaluate it as {spec.env!r} or pick a run of {env!r}")
    ckpt, kind = choose_checkpoint(run_dir, step, best)
    meta = ckpt.read_meta(step)
    want = driver.checkpoint_meta(spec)
    for key in ("env", "algo", "num_seeds"):  # before building anything
        if meta.get(key) != want[key]:
            raise CheckpointError(f"checkpoint {ckpt.directory}/{meta.get('step')} was made with "
                                  f"{key}={meta.get(key)!r}, but {run_dir}/config.json has "
                                  f"{key}={want[key]!r}")
    _check_network(run_dir, meta.get("network", {}), want["network"])
    if env_overrides is not None and env_overrides != spec.env_overrides:
        trained_layout = driver.build(spec)[0].layout
        spec = dataclasses.replace(spec, env_overrides=dict(env_overrides))
        env_obj, trainer = driver.build(spec)
        if env_obj.layout != trained_layout:
            was = {x.name: x for x in trained_layout.sensors}
            now = {x.name: x for x in env_obj.layout.sensors}
            differ = sorted(n for n in was.keys() | now.keys() if was.get(n) != now.get(n))
            raise CheckpointError(
                f"the env with overrides {env_overrides} observes sensors {differ} otherwise than "
                f"run {run_dir} was trained on ({env_obj.layout.obs_size} numbers, trained on "
                f"{trained_layout.obs_size}): its policy cannot read them")
    else:
        env_obj, trainer = driver.build(spec)
    keys = jax.random.split(jax.random.PRNGKey(spec.seed), spec.num_seeds)
    like = jax.eval_shape(jax.vmap(trainer.init), keys)
    expect = {k: want[k] for k in ("env", "algo", "num_seeds")}
    if kind == "export":
        like = jax.eval_shape(jax.vmap(trainer.agent_params), like)
        params, meta = ckpt.restore(like, step, expect=expect)
    elif kind == "portable":
        transient = tuple(getattr(trainer, "transient_fields", ()))
        part, meta = ckpt.restore(driver._portable(like, transient), step, expect=expect)

        def agent_params(part):  # the transient fields, which agent_params does not read, as zeros
            zeros = {f: jax.tree.map(lambda s: jax.numpy.zeros(s.shape, s.dtype), getattr(like, f))
                     for f in transient}
            return jax.vmap(trainer.agent_params)(dataclasses.replace(like, **part, **zeros))

        params = jax.jit(agent_params)(part)
    else:
        state, meta = ckpt.restore(like, step, expect=expect)
        params = jax.jit(jax.vmap(trainer.agent_params))(state)
    return LoadedRun(run_dir, spec, env_obj, trainer, params, int(meta["step"]))


def _check_network(run_dir, saved: dict, current: dict) -> None:
    """Fields both records have must agree (JSON turns tuples into lists, so compare as JSON)."""
    norm = lambda v: json.loads(json.dumps(v))  # noqa: E731
    diff = {k: (saved[k], current[k]) for k in set(saved) & set(current)
            if norm(saved[k]) != norm(current[k])}
    if diff:
        lines = [f"  {k}: checkpoint {a!r}, config.json {b!r}" for k, (a, b) in sorted(diff.items())]
        raise CheckpointError(f"the checkpoints of {run_dir} were made by another network than "
                              f"its config.json describes:\n" + "\n".join(lines[:8]))
