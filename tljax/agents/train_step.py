"""The pre-training loop itself: a fresh train state, one iteration, and chunks of iterations.

One iteration (:func:`step_at`) acts in every env, stores what is ready (:mod:`storage`),
resets finished envs, takes the DQN updates (:mod:`losses`) and, on schedule, evaluates and
promotes the curriculum (:mod:`evaluation`). Everything, keys included, lives in the
:class:`~tljax.agents.records.TrainState`, so a chunk of any size continues a run exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tljax.agents import policy
from tljax.agents.evaluation import evaluate
from tljax.agents.losses import apply_update
from tljax.agents.records import EnvSlots, Metrics, TrainState, Transition
from tljax.agents.replay import replay_init
from tljax.agents.storage import store_her, store_ready
from tljax.agents.train_setup import (
    TrainSetup,
    allowed,
    epsilon_at,
    reset_envs,
    sample_level_task,
    step_envs,
    task_q,
)
from tljax.envs.wrappers import task_step
from tljax.logic import remaining_suffixes
from tljax.networks.shield import stack_params

_task_step = jax.vmap(task_step)  # the TaskWrapper's "pretrain" episode rules
_suffixes = jax.vmap(remaining_suffixes)


def init_state(setup: TrainSetup, key: jax.Array, level: jax.Array | None = None) -> TrainState:
    """A fresh state whose curriculum (and first tasks) start at ``level`` (``int32[]``; None:
    ``config.start_level``)."""
    config = setup.config
    n_envs, horizon = config.num_envs, config.max_episode_steps
    multi_step_returns = config.n_step > 1
    key_net, key_env, key_task, key_next = jax.random.split(key, 4)
    obs, env_state = reset_envs(setup, jax.random.split(key_env, n_envs), setup.train_params)
    level = jnp.asarray(config.start_level if level is None else level, jnp.int32)
    task = jax.vmap(lambda k: sample_level_task(setup, k, level))(
        jax.random.split(key_task, n_envs)
    )
    params = setup.network.init(key_net, obs[:1], _suffixes(task)[:1])
    example = Transition(
        obs=obs[0],
        action=jnp.zeros((), jnp.int32),
        next_obs=obs[0],
        paths=task.paths[0],
        pointers=task.pointers[0],
        next_pointers=task.pointers[0],
        steps=jnp.ones((), jnp.int8),
        reach_steps=jnp.zeros_like(task.pointers[0]),
        far_obs=obs[0] if multi_step_returns else None,
        far_pointers=task.pointers[0] if multi_step_returns else None,
    )
    ep_obs = jnp.zeros((n_envs, horizon + 1, *obs.shape[1:]), obs.dtype)
    envs = EnvSlots(
        env_state=env_state,
        obs=obs,
        task=task,
        t=jnp.zeros((n_envs,), jnp.int32),
        ep_obs=ep_obs.at[:, 0].set(obs),
        ep_actions=jnp.zeros((n_envs, horizon), jnp.int32),
        ep_letters=jnp.full((n_envs, horizon), -1, jnp.int8),
        ep_pointers=jnp.zeros((n_envs, horizon + 1, config.max_paths), jnp.int8)
        .at[:, 0]
        .set(task.pointers),
    )
    return TrainState(
        params=params,
        target_params=jax.tree.map(jnp.copy, params),
        opt_state=setup.optimizer.init(params),
        replay=replay_init(example, config.buffer_capacity),
        envs=envs,
        key=key_next,
        iteration=jnp.zeros((), jnp.int32),
        updates=jnp.zeros((), jnp.int32),
        level=level,
        last_eval=jnp.float32(-1.0),
        episodes=jnp.zeros((), jnp.int32),
        successes=jnp.zeros((), jnp.int32),
        ema_params=None if config.ema_tau is None else jax.tree.map(jnp.copy, params),
    )


def step_at(
    setup: TrainSetup,
    state: TrainState,
    iteration: jax.Array,
    updates_from: jax.Array | int = 0,
) -> tuple[TrainState, Metrics]:
    """One iteration; ``iteration`` (== ``state.iteration``) drives the ``lax.cond``s, so
    that under ``vmap(step_at, in_axes=(None, 0, None, None))`` they stay conditionals. No
    update is taken before ``learning_starts`` env steps nor before iteration ``updates_from``."""
    config = setup.config
    n_envs, horizon = config.num_envs, config.max_episode_steps
    keys = jax.random.split(state.key, 9)
    key_next, key_eps, key_act, key_rand, key_env, key_reset, key_her, key_upd, key_eval = keys
    envs = state.envs

    # 1. act
    eps = epsilon_at(state.iteration, config)
    q = task_q(setup, state.params, envs.obs, envs.task)
    mask = allowed(setup, envs.obs)
    explore = jax.random.uniform(key_eps, (n_envs,)) < eps
    random_action = policy.uniform_action(key_rand, mask, n_envs, setup.num_actions)
    action = jnp.where(explore, random_action, policy.greedy(key_act, q, mask))

    # 2. env step and task progress
    next_obs, env_state, env_reward, env_terminated, env_truncated, info = step_envs(
        setup, jax.random.split(key_env, n_envs), envs.env_state, action, setup.train_params
    )
    letter = info["letter"].astype(jnp.int32)
    next_task, success, _, terminated, truncated = _task_step(
        envs.task, letter, env_reward, env_terminated.astype(bool), env_truncated.astype(bool)
    )
    t_next = envs.t + 1
    done = terminated | truncated | (t_next >= horizon)
    rows = jnp.arange(n_envs)
    t_slot = jnp.minimum(envs.t, horizon - 1)
    envs = envs.replace(
        ep_obs=envs.ep_obs.at[rows, t_slot + 1].set(next_obs),
        ep_actions=envs.ep_actions.at[rows, t_slot].set(action),
        ep_letters=envs.ep_letters.at[rows, t_slot].set(letter.astype(jnp.int8)),
        ep_pointers=envs.ep_pointers.at[rows, t_slot + 1].set(next_task.pointers),
        task=next_task,
    )
    replay = store_ready(setup, state.replay, envs, next_obs, done, t_next)

    # 3. HER on episodes that just ended unsuccessfully
    if config.her:
        replay = store_her(setup, replay, key_her, envs, done & ~success, t_next)

    # 4. reset finished envs (computed for every env and selected: the pool makes it a gather)
    key_reset_env, key_reset_task = jax.random.split(key_reset)
    reset_obs, reset_state = reset_envs(
        setup, jax.random.split(key_reset_env, n_envs), setup.train_params
    )
    reset_task = jax.vmap(lambda k: sample_level_task(setup, k, state.level))(
        jax.random.split(key_reset_task, n_envs)
    )

    def pick(new, old):
        mask = done.reshape(done.shape + (1,) * (old.ndim - 1))
        return jnp.where(mask, new, old)

    obs = pick(reset_obs, next_obs)
    envs = envs.replace(
        env_state=jax.tree.map(pick, reset_state, env_state),
        obs=obs,
        task=jax.tree.map(pick, reset_task, next_task),
        t=jnp.where(done, 0, t_next).astype(jnp.int32),
        ep_obs=envs.ep_obs.at[:, 0].set(pick(obs, envs.ep_obs[:, 0])),
        ep_letters=jnp.where(done[:, None], jnp.int8(-1), envs.ep_letters),
        ep_pointers=envs.ep_pointers.at[:, 0].set(
            pick(reset_task.pointers, envs.ep_pointers[:, 0])
        ),
    )
    state = state.replace(
        replay=replay,
        envs=envs,
        episodes=state.episodes + done.sum(dtype=jnp.int32),
        successes=state.successes + success.sum(dtype=jnp.int32),
    )

    # 5. DQN updates once learning_starts env steps have been taken
    def do_updates(s: TrainState):
        losses = []
        for key_batch in jax.random.split(key_upd, config.updates_per_iteration):
            s, loss = apply_update(setup, s, key_batch)
            losses.append(loss)
        return s, jnp.mean(jnp.stack(losses))

    ready = ((iteration + 1) * n_envs >= config.learning_starts) & (iteration >= updates_from)
    state, loss = jax.lax.cond(
        ready, do_updates, lambda s: (s, jnp.zeros((), jnp.float32)), state
    )

    # 6. evaluation and curriculum
    run_eval = (iteration + 1) % config.eval_every == 0
    eval_level = jnp.minimum(state.level, config.top_level)

    def score(params):
        return evaluate(setup, params, key_eval, eval_level, config.eval_episodes)

    if state.ema_params is None:
        success_rate = jax.lax.cond(
            run_eval, lambda: score(state.params), lambda: jnp.float32(-1.0)
        )
        ema_success = jnp.float32(-1.0)
    else:  # the average on the same key: the same layouts, tasks and tie-breaks
        success_rate, ema_success = jax.lax.cond(
            run_eval,
            lambda: jax.vmap(score)(stack_params([state.params, state.ema_params])),
            lambda: jnp.full((2,), -1.0, jnp.float32),
        )
    top = config.top_level + (1 if config.mixed_phase else 0)
    promoted_on = ema_success if config.promote_on == "ema" else success_rate
    promote = run_eval & (promoted_on > config.promote_threshold) & (state.level < top)
    level = (state.level + promote).astype(jnp.int32)
    state = state.replace(
        key=key_next,
        iteration=state.iteration + 1,
        level=level,
        last_eval=jnp.where(run_eval, success_rate, state.last_eval),
    )
    metrics = Metrics(
        loss=loss.astype(jnp.float32),
        level=level,
        eval_success=success_rate,
        eval_level=jnp.where(run_eval, eval_level, -1).astype(jnp.int32),
        finished=done.sum(dtype=jnp.int32),
        succeeded=success.sum(dtype=jnp.int32),
        epsilon=eps,
        q_mean=policy.masked(q, mask, 0.0).max(-1).mean(),
        ema_eval_success=ema_success,
    )
    return state, metrics


def step(setup: TrainSetup, state: TrainState) -> tuple[TrainState, Metrics]:
    """One iteration at ``state.iteration``."""
    return step_at(setup, state, state.iteration)


def run(setup: TrainSetup, state: TrainState, num_iterations: int) -> tuple[TrainState, Metrics]:
    """``num_iterations`` (static) iterations in one scan; metrics stacked ``[num_iterations]``."""
    return jax.lax.scan(lambda s, _: step(setup, s), state, None, length=num_iterations)


def make_chunk(setup: TrainSetup, size: int, *, seeds: bool = False):
    """``chunk(state, n, updates_from=0) -> (state, Metrics[size])``: the first ``n <= size``
    iterations of a scan of static length ``size`` (see :class:`tljax.agents.pretrain.Trainer`);
    with ``seeds`` the state is a stack of runs stepped together under ``vmap``."""
    multi_step = jax.vmap(
        lambda s, iteration, updates_from: step_at(setup, s, iteration, updates_from),
        in_axes=(0, None, None),
    )

    def chunk(
        state: TrainState, num_iterations: jax.Array, updates_from: jax.Array | int = 0
    ) -> tuple[TrainState, Metrics]:
        def one_step(s: TrainState) -> tuple[TrainState, Metrics]:
            if seeds:
                return multi_step(s, s.iteration[0], updates_from)
            return step_at(setup, s, s.iteration, updates_from)

        return scan_chunk(one_step, state, num_iterations, size)

    return chunk


def scan_chunk(one_step, state, num_iterations: jax.Array, size: int):
    """``(state, metrics [size, ...])``: ``one_step`` (``state -> (state, Metrics)``) for the
    first ``num_iterations`` (traced) of ``size`` (static) scan steps; the metrics of the
    skipped tail are zeros with ``level = -1``."""

    one_step = jax.jit(one_step)  # traced once: the shapes below and the cond share the trace

    def skip(s):
        _, zeros = jax.eval_shape(one_step, s)
        zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), zeros)
        return s, zeros.replace(level=jnp.full(zeros.level.shape, -1, jnp.int32))

    def body(carry, i):
        s, n = carry
        s, m = jax.lax.cond(i < n, one_step, skip, s)
        return (s, n), m

    (state, _), metrics = jax.lax.scan(
        body, (state, jnp.asarray(num_iterations, jnp.int32)), jnp.arange(size)
    )
    return state, metrics
