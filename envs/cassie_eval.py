"""Commandability of a Cassie policy in simulation (the paper's Table 1), for eval.py.

Two tests, each from the home keyframe at rest (the same start as training episodes), facing +x,
nominal dynamics, no pushes, the command held fixed for the whole test (``perturb=True``: each
trial from a gait phase, pelvis velocity noise and, where the env randomises, dynamics drawn
from its key, so that the trials of a deterministic policy differ):

* ``forward``: command 0.25 m/s forward; time until the pelvis has travelled 2.43 m (8 ft) along
  its initial heading. Ideal 9.72 s.
* ``turn``: command 15 deg/s turning in place; time until the pelvis has turned 360 deg. The
  paper starts Cassie at the centre of a 50 cm circle (centre = midpoint of the feet) and counts a
  trial as successful when that centre stays within 10 cm of the circle; we read this as: the
  centre never drifts more than 0.25 + 0.10 = 0.35 m from where it started. Ideal 24 s.

A fall (the env's termination test, or a non-finite state) before completion is a failure.

A test needs its command in the observation: an env built without ``yaw_rate`` in
``config.commands`` never sees (nor trains on) a turn command, so ``make_commandability`` refuses
the turn test for it (``unobserved_command``) instead of scoring a policy that cannot know.

``make_commandability(env, act_fn, test)`` returns a pure, jittable ``run(params, mask, key)``
that ``jax.vmap`` maps over masks and keys (e.g. every single-sensor failure at once). ``act_fn``
follows ``rme_jax.algo.Agent.act``: ``act_fn(params, obs[B, obs], mask[B, K], carry, reset[B],
key) -> (action[B, 10], carry)``; here B = 1.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp

from envs.cassie import COMMANDS, yaw_of  # COMMANDS: (vx, vy, yaw_rate), the order of TESTS' commands

FORWARD_SPEED = 0.25  # m/s
FORWARD_DISTANCE = 2.43  # m
TURN_RATE = math.radians(15.0)  # rad/s
CIRCLE_RADIUS = 0.25  # m (50 cm diameter)
CIRCLE_TOLERANCE = 0.10  # m
TESTS = {
    # command (vx, vy, yaw_rate), goal (m or rad), ideal seconds
    "forward": ((FORWARD_SPEED, 0.0, 0.0), FORWARD_DISTANCE, FORWARD_DISTANCE / FORWARD_SPEED),
    "turn": ((0.0, 0.0, TURN_RATE), 2 * math.pi, 2 * math.pi / TURN_RATE),
}


def unobserved_command(env, test: str) -> str | None:
    """Why ``test`` cannot be run on ``env`` (a command it needs is not observed), else None."""
    command, _, _ = TESTS[test]
    observed = tuple(getattr(getattr(env, "config", None), "commands", COMMANDS))
    missing = [n for n, v in zip(COMMANDS, command) if v != 0 and n not in observed]
    if missing:
        return (f"the {test!r} test commands {', '.join(missing)}, which this env does not observe "
                f"(config.commands = {observed})")
    return None


def make_commandability(env, act_fn: Callable, test: str, max_seconds: float | None = None,
                        init_carry: Callable[[Any], Any] | None = None, perturb: bool = False):
    """Build ``run(params, mask[K], key) -> dict`` of scalars for one commandability test.

    Args:
      env: a Cassie env (its config's randomisation and pushes are ignored by the test reset).
      act_fn: the policy, as ``Agent.act`` (deterministic actions are the caller's choice).
      test: 'forward' or 'turn'.
      max_seconds: simulated time limit (default: twice the ideal time).
      init_carry: ``params -> carry`` for a batch of one (e.g. ``lambda p: agent.init_carry(p, 1)``).
      perturb: start each trial from ``env.eval_reset(key, command, perturb=True)`` (a gait
        phase, pelvis velocity noise and, where the env randomises, dynamics drawn from the trial's
        key) instead of the same keyframe, so that trials of a deterministic policy differ.
    Returns:
      run(params, mask, key) -> dict(time_s, success, fell, completed, progress, max_drift_m):
      time_s is the completion time (max_seconds when not completed); progress is metres
      ('forward') or degrees ('turn') at the end; max_drift_m is the largest distance of the feet
      midpoint from its start up to completion.
    """
    if test not in TESTS:
        raise ValueError(f"unknown commandability test {test!r}; valid: {', '.join(TESTS)}")
    why = unobserved_command(env, test)
    if why is not None:
        raise ValueError(why)
    command, goal, ideal = TESTS[test]
    max_seconds = 2 * ideal if max_seconds is None else max_seconds
    n_steps = int(math.ceil(max_seconds / env.dt))
    max_drift = CIRCLE_RADIUS + CIRCLE_TOLERANCE

    def centre(data):
        return data.site_xpos[env.foot_sites, :2].mean(0)

    def run(params, mask, key):
        k_reset, k_act = jax.random.split(key)
        command_ = jnp.asarray(command, jnp.float32)
        state = env.eval_reset(k_reset, command_, perturb=True) if perturb else env.eval_reset(k_reset, command_)
        data0 = state.pipeline_state
        xy0, c0, yaw0 = data0.qpos[0:2], centre(data0), yaw_of(data0.qpos[3:7])
        heading0 = jnp.stack([jnp.cos(yaw0), jnp.sin(yaw0)])  # eval_reset faces +x (yaw0 = 0)
        carry0 = init_carry(params) if init_carry is not None else None

        def body(c, t):
            st, pcarry, yaw_prev, turned, done_t, fell, drift = c
            action, pcarry = act_fn(params, st.obs[None], mask[None], pcarry, (t == 0)[None],
                                    jax.random.fold_in(k_act, t))
            st = env.step(st, action[0])
            data = st.pipeline_state
            yaw = yaw_of(data.qpos[3:7])
            turned = turned + jnp.mod(yaw - yaw_prev + jnp.pi, 2 * jnp.pi) - jnp.pi
            progress = jnp.dot(data.qpos[0:2] - xy0, heading0) if test == "forward" else turned
            finished = jnp.isfinite(done_t)
            down = (env.fallen(data) > 0) | (st.info["nan"] > 0)
            fell = fell | (down & ~finished)
            drift = jnp.where(finished | fell, drift, jnp.maximum(drift, jnp.linalg.norm(centre(data) - c0)))
            reached = (progress >= goal) & ~finished & ~fell
            done_t = jnp.where(reached, (t + 1) * env.dt, done_t)
            return (st, pcarry, yaw, turned, done_t, fell, drift), progress

        init = (state, carry0, yaw0, jnp.zeros(()), jnp.full((), jnp.inf), jnp.zeros((), bool),
                jnp.zeros(()))
        (_, _, _, _, done_t, fell, drift), progress = jax.lax.scan(body, init, jnp.arange(n_steps))
        completed = jnp.isfinite(done_t)
        success = completed & ~fell
        if test == "turn":
            success = success & (drift <= max_drift)
        last = progress[-1] if test == "forward" else jnp.degrees(progress[-1])
        return dict(time_s=jnp.where(completed, done_t, max_seconds), success=success, fell=fell,
                    completed=completed, progress=last, max_drift_m=drift)

    return run


def commandability(env, act_fn: Callable, params, mask, key, max_seconds: float | None = None,
                   test: str = "forward", init_carry: Callable[[Any], Any] | None = None) -> dict:
    """One jitted run of :func:`make_commandability` (compiles on every call; for many calls build
    the function once and ``jax.jit``/``jax.vmap`` it)."""
    run = make_commandability(env, act_fn, test, max_seconds, init_carry)
    return jax.jit(run)(params, mask, key)
