"""MJX environments of rme_jax and their registry.

>>> import envs
>>> env = envs.make("walker-walk")                       # default config
>>> env = envs.make("walker-run", episode_length=500)    # overrides of the config dataclass
>>> envs.names()
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Callable

from rme_jax.sensors import UnknownNameError


def _walker(task: str):
    def build(**overrides):
        from envs.walker import Walker, WalkerConfig

        return Walker(_override(WalkerConfig(task=task), overrides))

    def config():
        from envs.walker import WalkerConfig

        return WalkerConfig(task=task)

    return build, config


def _cassie():
    def build(**overrides):
        from envs.cassie import Cassie, CassieConfig

        return Cassie(_override(CassieConfig(), overrides))

    def config():
        from envs.cassie import CassieConfig

        return CassieConfig()

    return build, config


def _probe():
    def build(**overrides):
        from envs.probe import ProbeConfig, ProbeReach

        return ProbeReach(_override(ProbeConfig(), overrides))

    def config():
        from envs.probe import ProbeConfig

        return ProbeConfig()

    return build, config


_REGISTRY: dict[str, tuple[Callable[..., Any], Callable[[], Any]]] = {
    "walker-walk": _walker("walk"),
    "walker-run": _walker("run"),
    "walker-walk-backwards": _walker("walk-backwards"),
    "walker-run-backwards": _walker("run-backwards"),
    "cassie": _cassie(),
    "probe-reach": _probe(),  # pure-JAX task for fast learning tests
}


def names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def _entry(name: str):
    if name not in _REGISTRY:
        raise UnknownNameError("environment", name, names())
    return _REGISTRY[name]


def default_config(name: str):
    """The config dataclass ``make(name)`` uses when given no overrides."""
    return _entry(name)[1]()


def make(name: str, config=None, **overrides):
    """Build a registered environment. ``config`` replaces the default; ``overrides`` edit it."""
    build, _ = _entry(name)
    base = _fields(config) if config is not None else {}
    return build(**{**base, **overrides})


def layout(name: str):
    """The sensor layout of a registered environment, without building its model."""
    _entry(name)
    if name.startswith("walker-"):
        from envs.walker import LAYOUT
    elif name == "probe-reach":
        from envs.probe import LAYOUT
    else:
        from envs.cassie import LAYOUT
    return LAYOUT


# Episode length given to an env whose time limit brax's training wrappers own (see below).
NO_TIME_LIMIT = 2**30


def make_for_brax_training(name: str, **overrides):
    """An env for brax's own trainers (``brax.envs.training.wrap``: EpisodeWrapper's time limit,
    AutoResetWrapper). brax's auto-reset restores only the pipeline state and observation, not
    this env's own step counter (``info['t']``): with the env's time limit left on, once the first
    episode ends every later step is "truncated" and reset, and brax trains on first steps only.
    So the env's limit is switched off here and brax's ``episode_length`` is the only one."""
    if "episode_length" in overrides:
        raise ValueError("give the episode length to brax's trainer (episode_length=...), not the env")
    return make(name, episode_length=NO_TIME_LIMIT, **overrides)


def physics_presets(name: str) -> dict:
    """Named solver settings of a registered environment (``--env-set physics=NAME``)."""
    return named_configs(name, "physics")


def stage_env_sets(name: str, stage: int) -> list[str]:
    """``--stage N`` of train.py / eval.py as the ``--env-set`` items it stands for: the paper's
    robustness stages of Cassie (0 nominal, 1 dynamics randomisation, 2 that plus pushes;
    ``envs.cassie.stage_overrides``). Every field that some stage sets is given, at its default
    where stage N leaves it, so that ``--stage 0`` evaluates a stage-2 run under nominal
    dynamics. Raises ValueError for an env without stages or an unknown stage."""
    _entry(name)
    if name != "cassie":
        raise ValueError(f"--stage N is Cassie's (the paper's robustness stages); {name!r} has no "
                         f"stages: use --env-set FIELD=VALUE")
    from envs.cassie import STAGES, stage_overrides

    chosen, default = stage_overrides(stage), default_config(name)
    fields = sorted({k for over in STAGES.values() for k in over})
    fmt = lambda v: str(v).lower() if isinstance(v, bool) else str(v)  # noqa: E731
    return [f"{k}={fmt(chosen.get(k, getattr(default, k)))}" for k in fields]


def named_configs(name: str, field: str) -> dict:
    """Named values of a nested config field of a registered environment (``--env-set
    FIELD=NAME``): the walkers' solver settings (``physics``), Cassie's rewards (``reward``)."""
    _entry(name)
    if name.startswith("walker-") and field == "physics":
        from envs.walker import PHYSICS_PRESETS

        return dict(PHYSICS_PRESETS)
    if name == "cassie" and field == "reward":
        from envs.cassie import REWARD_PRESETS

        return dict(REWARD_PRESETS)
    return {}


def parse_env_sets(name: str, items: list[str], base: dict[str, Any] | None = None) -> dict[str, Any]:
    """``--env-set FIELD=VALUE`` items as overrides of env ``name``'s config (``make(name,
    **overrides)``). ``FIELD.SUB=VALUE`` sets a field of a nested config (Cassie's
    ``reward.weights``), whose own checks run here; ``FIELD=NAME`` picks a named value of a
    nested config (``physics=fast4`` on the walkers, ``reward=turning`` on Cassie), which
    later ``FIELD.SUB`` items then edit. A nested config is edited from its value in ``base``
    (overrides already in force, e.g. a run's) where it has one, else from the default.
    Raises ValueError naming the valid fields or presets."""
    from rme_jax.config import _parser_for

    cfg = default_config(name)
    hints = typing.get_type_hints(type(cfg))
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--env-set expects FIELD=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        key, _, sub = key.partition(".")
        if key not in hints:
            raise ValueError(f"unknown field {key!r} of {type(cfg).__name__}; valid: "
                             f"{', '.join(f.name for f in dataclasses.fields(cfg))}")
        if sub:
            current = out.get(key, (base or {}).get(key, getattr(cfg, key)))
            if not dataclasses.is_dataclass(current):
                raise ValueError(f"{key!r} of {type(cfg).__name__} has no fields ({item!r})")
            sub_hints = typing.get_type_hints(type(current))
            if sub not in sub_hints:
                raise ValueError(f"unknown field {sub!r} of {type(current).__name__}; valid: "
                                 f"{', '.join(f.name for f in dataclasses.fields(current))}")
            out[key] = dataclasses.replace(current, **{sub: _parser_for(sub_hints[sub])(value)})
            continue
        presets = named_configs(name, key)
        if presets or key == "physics":  # a named value of a nested config
            if value not in presets:
                raise ValueError(f"unknown {key} preset {value!r} for {name}; valid: "
                                 f"{', '.join(presets) or '(none: this env has one setting)'}")
            out[key] = presets[value]
            continue
        out[key] = _parser_for(hints[key])(value)
    return out


def _fields(config) -> dict[str, Any]:
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}


def _override(config, overrides: dict[str, Any]):
    valid = {f.name for f in dataclasses.fields(config)}
    unknown = set(overrides) - valid
    if unknown:
        raise ValueError(f"unknown config fields {sorted(unknown)} for {type(config).__name__}; "
                         f"valid: {', '.join(sorted(valid))}")
    return dataclasses.replace(config, **overrides)
