"""Offline shield pre-training: DQN with temporal-logic HER and a curriculum, as one lax.scan.

``make_train(config)`` returns a :class:`Trainer` of pure functions. One *iteration* (``step``):

1. act in all ``num_envs`` envs, epsilon-greedy on the task value ``max_paths Q_s``;
2. step the envs, progress each task on the entered letter; an episode ends on success (a
   termination) or at ``max_episode_steps`` (a truncation); store every transition as an
   ``n_step`` transition once its ``n_step`` steps are known (the last steps of an episode are
   stored shorter, when it ends);
3. relabel up to ``her_episodes_per_iteration`` of the episodes that just ended unsuccessfully
   (:mod:`tljax.agents.her`) and store their valid prefix;
4. reset finished envs with a fresh layout and a task of the current level;
5. one or more DQN updates on uniform replay samples (per-path targets, :mod:`tljax.agents.dqn`),
   Polyak target update (and, with ``ema_tau``, a Polyak average of the online params);
6. every ``eval_every`` iterations, evaluate greedily on fresh layouts and fresh random tasks of
   the current level, and promote the level when success exceeds ``promote_threshold`` (the
   average, when kept, is scored on the same episodes but does not steer the curriculum).

With ``config.holdout`` (default) training tasks and HER relabels never contain a held-out path
and test tasks consist of held-out paths only (:mod:`tljax.agents.curriculum`), so evaluation is
on tasks the shield never trained on (for levels >= 2).

Everything, keys included, lives in :class:`TrainState`, so running ``n`` iterations in chunks of
any size gives the same state, and a checkpointed state resumes bit-exactly.

Cost note: a finished env's reset is computed for *every* env each iteration and selected with
``jnp.where`` (a vmapped ``cond`` would run both branches anyway).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from tljax.agents import policy
from tljax.agents.config import PretrainConfig
from tljax.agents.curriculum import held_out, sample_test_task, sample_training_task
from tljax.agents.dqn import bootstrap_q, n_step_target, n_step_window, path_status, td_loss
from tljax.agents.her import relabel_episode
from tljax.agents.policy import build_network
from tljax.agents.replay import ReplayState, replay_add, replay_init, replay_sample
from tljax.logic import TaskState, path_lengths, progress, remaining_suffixes, satisfied
from tljax.networks.shield import ShieldEnsemble, ShieldQNetwork, stack_params


def make_env(name: str, max_episode_steps: int):
    """``(env, params)`` for pre-training on a named env.

    ``Toy-<size>x<size>-<letters>`` gives :mod:`tljax.agents.toy_env`; any other name goes to
    ``tljax.envs.make`` with the env's own time limit set to ``max_episode_steps`` and, for the
    Maze, ``terminate_on_target`` off (the offline task replaces the env reward).

    Raises:
        ValueError: a malformed Toy name (other names are checked by ``tljax.envs.make``).
    """
    if name.startswith("Toy"):
        from tljax.agents.toy_env import make_toy

        try:
            _, grid, letters = name.split("-")
            size = int(grid.split("x")[0])
            num_letters = int(letters)
        except ValueError as error:
            raise ValueError(f"env name {name!r}: expected Toy-<size>x<size>-<letters>") from error
        return make_toy(size=size, num_letters=num_letters)
    import tljax.envs

    overrides = {"max_steps": max_episode_steps}
    if name.startswith("Maze"):
        overrides["terminate_on_target"] = False
    return tljax.envs.make(name, **overrides)


def training_env_params(env, params, pool_size: int, seed: int):
    """Training params: with a pool of ``pool_size`` pre-sampled layouts when the env supports
    one (cheap resets; 0 keeps fresh layouts on every reset). Evaluation always uses ``params``
    (fresh layouts, almost surely outside the pool)."""
    if pool_size <= 0 or not hasattr(env, "make_layout_pool"):
        return params
    key = jax.random.fold_in(jax.random.key(seed), 0x9001)  # fixed by the seed: resumable
    return env.make_layout_pool(key, params, pool_size)


class Transition(struct.PyTreeNode):
    """One stored transition of a task-conditioned episode: step ``t`` and, for n-step returns,
    the ``steps`` steps from ``t``.

    Attributes:
        obs: ``[H, W, C]`` observation before step ``t``.
        action: ``int32[]`` action at step ``t``.
        next_obs: ``[H, W, C]`` observation after step ``t`` (pre-reset at an episode's end).
        paths: ``int8[max_paths, max_depth]`` the task's paths.
        pointers: ``int8[max_paths]`` task progress before step ``t``.
        next_pointers: ``int8[max_paths]`` task progress after step ``t``.
        steps: ``int8[]`` steps spanned, ``1..n_step`` (fewer than ``n_step`` only where the
            episode ended first).
        reach_steps: ``int8[max_paths]`` ``m`` when the path was completed on the ``m``-th
            step, else 0 (:func:`tljax.agents.dqn.n_step_window`).
        far_obs: ``[H, W, C]`` observation after ``steps`` steps; None when ``n_step == 1``.
        far_pointers: ``int8[max_paths]`` task progress after ``steps`` steps; None when
            ``n_step == 1``.
    """

    obs: jax.Array
    action: jax.Array
    next_obs: jax.Array
    paths: jax.Array
    pointers: jax.Array
    next_pointers: jax.Array
    steps: jax.Array
    reach_steps: jax.Array
    far_obs: jax.Array | None = None
    far_pointers: jax.Array | None = None


class EnvSlots(struct.PyTreeNode):
    """The running envs (all leaves batched over ``num_envs``).

    Attributes:
        env_state: env states.
        obs: ``[N, H, W, C]`` current observations.
        task: TaskState with ``paths [N, P, D]``, ``pointers [N, P]``.
        t: ``int32[N]`` steps taken in the current episode.
        ep_obs: ``[N, T + 1, H, W, C]`` observations of the current episode (``ep_obs[t + 1]`` is
            the observation after step ``t``).
        ep_actions: ``int32[N, T]``.
        ep_letters: ``int8[N, T]`` letter entered at each step, -1 for none.
        ep_pointers: ``int8[N, T + 1, P]`` task pointers before each step (``ep_pointers[t + 1]``
            after step ``t``).
    """

    env_state: Any
    obs: jax.Array
    task: TaskState
    t: jax.Array
    ep_obs: jax.Array
    ep_actions: jax.Array
    ep_letters: jax.Array
    ep_pointers: jax.Array


class TrainState(struct.PyTreeNode):
    """The whole training carry (a checkpoint saves exactly this).

    Attributes:
        params, target_params: online and target network parameters.
        opt_state: optax state.
        replay: the replay buffer of :class:`Transition`.
        envs: the running envs.
        key: PRNG key for the next iteration.
        iteration, updates: ``int32[]`` counters.
        level: ``int32[]`` curriculum level (``top_level + 1`` = mixed phase).
        last_eval: ``float32[]`` latest in-loop evaluation success (-1 before the first).
        episodes, successes: ``int32[]`` finished and successful training episodes.
        ema_params: with ``config.ema_tau``, the running average of ``params`` (the exported
            shield, see :func:`shield_params`); None without.
    """

    params: Any
    target_params: Any
    opt_state: Any
    replay: ReplayState
    envs: EnvSlots
    key: jax.Array
    iteration: jax.Array
    updates: jax.Array
    level: jax.Array
    last_eval: jax.Array
    episodes: jax.Array
    successes: jax.Array
    ema_params: Any = None


def shield_params(state: TrainState) -> Any:
    """The parameters a run exports as its shield: the weight average when the run keeps one
    (``config.ema_tau``), else the online parameters."""
    return state.params if state.ema_params is None else state.ema_params


class Metrics(struct.PyTreeNode):
    """Per-iteration metrics (stacked by the scan).

    Attributes:
        loss: ``float32[]`` mean TD loss of this iteration's updates (0 before learning starts).
        level: ``int32[]`` level after this iteration.
        eval_success: ``float32[]`` evaluation success this iteration, -1 when none ran.
        eval_level: ``int32[]`` level that evaluation used (-1 when none ran).
        finished, succeeded: ``int32[]`` training episodes that ended / succeeded this iteration.
        epsilon: ``float32[]``.
        q_mean: ``float32[]`` mean acting task value (a sanity signal).
        ema_eval_success: ``float32[]`` the weight average's success on the evaluation's
            episodes, -1 when none ran or no average is kept.
    """

    loss: jax.Array
    level: jax.Array
    eval_success: jax.Array
    eval_level: jax.Array
    finished: jax.Array
    succeeded: jax.Array
    epsilon: jax.Array
    q_mean: jax.Array
    ema_eval_success: jax.Array


class Trainer(NamedTuple):
    """Pure functions built by :func:`make_train`.

    Attributes:
        config: the config they were built from.
        network: the flax module (a :class:`ShieldEnsemble` of them with ``ensemble > 1``).
        init: ``(key, level=None) -> TrainState``, a fresh state whose curriculum (and first
            tasks) start at ``level`` (``int32[]``; None: ``config.start_level``).
        step: ``TrainState -> (TrainState, Metrics)``, one iteration.
        run: ``(TrainState, num_iterations) -> (TrainState, Metrics[num_iterations])``, a scan of
            ``step`` (``num_iterations`` static).
        make_chunk: ``(size, *, seeds=False) -> chunk`` where ``chunk(state, n, updates_from=0)
            -> (TrainState, Metrics[size])`` runs the first ``n <= size`` iterations of a scan
            of static length ``size`` (``n`` is traced: one compile serves every ``n``; metrics
            of skipped iterations are zeros with ``level = -1``), taking no update in iterations
            before ``updates_from`` (traced too; the refill of a new replay, see
            :func:`tljax.agents.runner.pretrain`). With ``seeds=True`` the state is a stack of
            independent runs (``jax.vmap(init)(keys)``, leading axis ``[num_seeds]``) stepped
            together under ``vmap``; metrics get a ``[size, num_seeds]`` shape. All seeds share
            the iteration counter, so the update and evaluation conditionals stay conditionals;
            each seed equals its own single-seed run up to float rounding.
        train: ``key -> (TrainState, Metrics[total_iterations])``, pure and jittable end to end.
        evaluate: ``(params, key, level, num_episodes, max_num_paths=None, epsilon=0.0) ->
            float32[]`` greedy (with ``epsilon > 0``: epsilon-greedy) success rate within
            ``max_episode_steps`` on fresh layouts and fresh random tasks whose paths all have
            length ``level``, with ``min_paths..max_num_paths`` paths (default: the training
            range); ``num_episodes`` and ``max_num_paths`` static. The in-loop evaluation and
            the curriculum use greedy.
        act: ``(params, key, obs [N, ...], task, epsilon=0.0) -> int32[N]``, the shield's
            policy: greedy on the task value ``max_paths Q_s``, random with probability
            ``epsilon``; with ``mask_blocked_actions`` only among the env's ``action_mask``.
        rollout: ``(params, key, obs, env_state, task, env_params, epsilon=0.0) -> (done
            bool[N], env_states [T, N, ...])``, ``act`` for ``max_episode_steps`` steps.
        task_q: ``(params, obs [N, ...], task) -> float[N, A]``, the task values ``act`` is
            greedy on (max over the task's remaining paths of ``Q_s``).
        sample_level_task: ``(key, level) -> TaskState`` training task of a level.
    """

    config: PretrainConfig
    network: ShieldQNetwork | ShieldEnsemble
    init: Any
    step: Any
    run: Any
    make_chunk: Any
    train: Any
    evaluate: Any
    act: Any
    rollout: Any
    sample_level_task: Any
    task_q: Any


def epsilon_at(iteration: jax.Array, config: PretrainConfig) -> jax.Array:
    """Linear epsilon schedule from ``epsilon_start`` to ``epsilon_end``."""
    return policy.linear_epsilon(
        iteration, config.epsilon_start, config.epsilon_end, config.epsilon_decay_iterations
    )


def make_train(config: PretrainConfig, env=None, env_params=None, ensemble: int = 1) -> Trainer:
    """Builds the pre-training functions for ``config``.

    Args:
        config: the run's config (not mutated).
        env, env_params: an env obeying the tljax env contract; by default
            ``make_env(config.env, config.max_episode_steps)``. Training resets draw from a
            layout pool built from ``env_params`` (see :func:`training_env_params`); evaluation
            uses ``env_params`` itself.
        ensemble: ``k > 1``: the shield is the mean reachability of ``k`` networks of the
            config's shape, with parameters stacked on a leading ``[k]`` axis
            (:class:`tljax.networks.ShieldEnsemble`); ``evaluate-shield`` scores saved shields
            together this way.

    Returns:
        A :class:`Trainer`.
    """
    if ensemble < 1:
        raise ValueError(f"ensemble must be at least 1, got {ensemble}")
    if env is None:
        env, env_params = make_env(config.env, config.max_episode_steps)
    eval_params = env_params
    train_params = training_env_params(env, env_params, config.layout_pool_size, config.seed)
    num_letters = int(env.num_letters)
    num_actions = int(env.num_actions)
    n_envs, horizon = config.num_envs, config.max_episode_steps
    multi_step_returns = config.n_step > 1
    if config.mask_blocked_actions and not hasattr(env, "action_mask"):
        raise ValueError(
            f"config field 'mask_blocked_actions' needs an env with action_mask; {config.env!r} "
            "has none"
        )
    net = build_network(config, num_actions, num_letters)
    if ensemble > 1:
        net = ShieldEnsemble(net, ensemble)
    optimizer = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate)
    )
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    v_progress = jax.vmap(progress)
    v_satisfied = jax.vmap(satisfied)
    v_suffixes = jax.vmap(remaining_suffixes)
    take_rows = jax.vmap(lambda x, i: x[i])  # x [B, T, ...], i [B, ...] -> x[b, i[b]]
    windows = jax.vmap(n_step_window, in_axes=(None, None, 0, None, None))  # many starts

    def sample_level_task(key: jax.Array, level: jax.Array) -> TaskState:
        return sample_training_task(
            key, level, num_letters=num_letters, max_paths=config.max_paths,
            max_depth=config.max_depth, min_paths=config.min_paths,
            max_num_paths=config.max_num_paths, top_level=config.top_level,
            lower_level_fraction=config.lower_level_fraction,
            mixed_lower_fraction=config.mixed_lower_fraction, exclude_held_out=config.holdout,
        )  # fmt: skip

    def exact_level_task(key: jax.Array, level: jax.Array, max_num_paths: int) -> TaskState:
        return sample_test_task(
            key, level, num_letters=num_letters, max_paths=config.max_paths,
            max_depth=config.max_depth, min_paths=min(config.min_paths, max_num_paths),
            max_num_paths=max_num_paths, held_out_only=config.holdout,
        )  # fmt: skip

    def task_q(params, obs: jax.Array, task: TaskState) -> jax.Array:
        """Task values ``[N, A]`` of batched observations and tasks."""
        return policy.task_q(net, params, obs, task)

    def allowed(obs: jax.Array) -> jax.Array | None:
        return policy.allowed_actions(env, eval_params, obs, config.mask_blocked_actions)

    def uniform_action(key: jax.Array, mask: jax.Array | None, count: int) -> jax.Array:
        return policy.uniform_action(key, mask, count, num_actions)

    def act(params, key: jax.Array, obs: jax.Array, task: TaskState,
            epsilon: float | jax.Array = 0.0) -> jax.Array:
        """``int32[N]`` greedy actions on the task value, random with probability ``epsilon``."""
        return policy.act(key, task_q(params, obs, task), allowed(obs), epsilon)

    def init(key: jax.Array, level: jax.Array | None = None) -> TrainState:
        key_net, key_env, key_task, key_next = jax.random.split(key, 4)
        obs, env_state = v_reset(jax.random.split(key_env, n_envs), train_params)
        level = jnp.asarray(config.start_level if level is None else level, jnp.int32)
        task = jax.vmap(sample_level_task, in_axes=(0, None))(
            jax.random.split(key_task, n_envs), level
        )
        params = net.init(key_net, obs[:1], v_suffixes(task)[:1])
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
            opt_state=optimizer.init(params),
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

    def loss_fn(params, target_params, batch: Transition) -> jax.Array:
        task = TaskState(paths=batch.paths, pointers=batch.pointers)
        suffixes = v_suffixes(task)
        q = net.apply(params, batch.obs, suffixes)  # [B, P, A]
        q_taken = jnp.take_along_axis(q, batch.action[:, None, None], axis=-1)[..., 0]  # [B, P]

        def next_q_at(obs, pointers):  # [B, P, A] target net (double DQN: [B, P, 1])
            next_suffixes = v_suffixes(TaskState(paths=batch.paths, pointers=pointers))
            mask = allowed(obs)
            mask = None if mask is None else mask[:, None]  # [B, 1, A]
            online = net.apply(params, obs, next_suffixes) if config.double_dqn else None
            return bootstrap_q(net.apply(target_params, obs, next_suffixes), mask, online)

        # targets_of(reach_steps [B, P], steps [B], next_q [B, P, A]) -> [B, P]
        targets_of = jax.vmap(
            jax.vmap(n_step_target, in_axes=(0, None, 0, None)), in_axes=(0, 0, 0, None)
        )
        targets = None
        if not multi_step_returns or config.n_step_bound:
            completed_now = (batch.reach_steps == 1).astype(jnp.int8)
            next_q = next_q_at(batch.next_obs, batch.next_pointers)
            targets = targets_of(completed_now, jnp.ones_like(batch.steps), next_q, config.gamma)
        if multi_step_returns:
            far_q = next_q_at(batch.far_obs, batch.far_pointers)
            far = targets_of(batch.reach_steps, batch.steps, far_q, config.gamma)
            targets = far if targets is None else jnp.maximum(targets, far)
        alive, _ = jax.vmap(path_status)(batch.paths, batch.pointers, batch.next_pointers)
        losses = td_loss(q_taken, targets, config.loss, config.huber_delta)
        weight = alive.astype(jnp.float32)
        return (losses * weight).sum() / jnp.maximum(weight.sum(), 1.0)

    def update(state: TrainState, key: jax.Array) -> tuple[TrainState, jax.Array]:
        batch = replay_sample(state.replay, key, config.batch_size)
        loss, grads = jax.value_and_grad(loss_fn)(state.params, state.target_params, batch)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        if config.mixed_learning_rate is not None:  # Adam's step is linear in its learning rate
            start = config.mixed_learning_rate_from_level or config.top_level + 1
            mixed = config.mixed_learning_rate / config.learning_rate
            for from_iteration, rate in config.mixed_learning_rate_steps:
                later = state.iteration >= from_iteration
                mixed = jnp.where(later, rate / config.learning_rate, mixed)
            ratio = jnp.where(state.level >= start, mixed, 1.0)
            updates = jax.tree.map(lambda u: u * ratio.astype(u.dtype), updates)
        params = optax.apply_updates(state.params, updates)
        target = optax.incremental_update(params, state.target_params, config.target_tau)
        ema = state.ema_params
        if config.ema_tau is not None:
            ema = optax.incremental_update(params, ema, config.ema_tau)
        return (
            state.replace(
                params=params, target_params=target, opt_state=opt_state,
                updates=state.updates + 1, ema_params=ema,
            ),  # fmt: skip
            loss,
        )

    def evaluate(
        params,
        key: jax.Array,
        level: jax.Array,
        num_episodes: int,
        max_num_paths: int | None = None,
        epsilon: float | jax.Array = 0.0,
    ) -> jax.Array:
        max_num_paths = config.max_num_paths if max_num_paths is None else max_num_paths
        key_env, key_task, key_run = jax.random.split(key, 3)
        obs, env_state = v_reset(jax.random.split(key_env, num_episodes), eval_params)
        task = jax.vmap(exact_level_task, in_axes=(0, None, None))(
            jax.random.split(key_task, num_episodes), jnp.asarray(level, jnp.int32), max_num_paths
        )
        done, _ = rollout(params, key_run, obs, env_state, task, eval_params, epsilon)
        return done.mean(dtype=jnp.float32)

    def rollout(params, key: jax.Array, obs: jax.Array, env_state: Any, task: TaskState,
                rollout_params: Any, epsilon: float | jax.Array = 0.0) -> tuple[jax.Array, Any]:
        """Runs the policy of :func:`act` for ``max_episode_steps`` steps from a batch of
        ``[N]`` initial observations, env states and tasks (no resets).

        Returns:
            ``(done bool[N], env_states)``: whether each task was satisfied within the horizon,
            and the env states after each step, stacked ``[T, N, ...]``.
        """
        n = obs.shape[0]

        def body(carry, key_t):
            obs, env_state, task, done = carry
            key_act, key_step = jax.random.split(key_t)
            action = act(params, key_act, obs, task, epsilon)
            obs, env_state, _, _, _, info = v_step(
                jax.random.split(key_step, n), env_state, action, rollout_params
            )
            task = v_progress(task, info["letter"].astype(jnp.int32))
            done = done | v_satisfied(task)
            return (obs, env_state, task, done), env_state

        done0 = jnp.zeros((n,), bool)
        (_, _, _, done), states = jax.lax.scan(
            body, (obs, env_state, task, done0), jax.random.split(key, horizon)
        )
        return done, states

    def store_her(replay: ReplayState, key: jax.Array, envs: EnvSlots, failed: jax.Array,
                  length: jax.Array) -> ReplayState:
        k = config.her_episodes_per_iteration
        key_pick, key_relabel = jax.random.split(key)
        scores = jnp.where(failed, jax.random.uniform(key_pick, (n_envs,)), -1.0)
        top_scores, picked = jax.lax.top_k(scores, k)
        picked_ok = top_scores >= 0.0
        rel = jax.vmap(relabel_episode)(
            jax.random.split(key_relabel, k),
            envs.task.paths[picked],
            envs.ep_letters[picked],
            length[picked],
        )
        ep_obs = envs.ep_obs[picked]  # [k, T + 1, ...]
        starts = jnp.arange(horizon, dtype=jnp.int32)
        ends = rel.keep.sum(axis=1, dtype=jnp.int32)  # [k] steps of the relabelled episodes
        lengths = path_lengths(TaskState(paths=rel.paths, pointers=rel.pointers[:, 0]))  # [k, P]
        stop, reach = jax.vmap(windows, in_axes=(0, 0, None, 0, None))(
            rel.pointers, lengths, starts, ends, config.n_step
        )  # [k, T] each
        stop = jnp.maximum(stop, starts + 1)  # rows past the end are dropped below
        batch = Transition(
            obs=ep_obs[:, :-1],
            action=envs.ep_actions[picked],
            next_obs=ep_obs[:, 1:],
            paths=jnp.broadcast_to(rel.paths[:, None], (k, horizon, *rel.paths.shape[1:])),
            pointers=rel.pointers[:, :-1],
            next_pointers=rel.pointers[:, 1:],
            steps=(stop - starts).astype(jnp.int8),
            reach_steps=reach,
            far_obs=take_rows(ep_obs, stop) if multi_step_returns else None,
            far_pointers=take_rows(rel.pointers, stop) if multi_step_returns else None,
        )
        valid = rel.keep & picked_ok[:, None]
        if config.holdout:  # a relabelled path must not leak a held-out test path into training
            new_paths = jnp.take_along_axis(rel.paths, rel.replaced[:, None, None], axis=1)[:, 0]
            valid = valid & ~held_out(new_paths, num_letters)[:, None]
        flat = jax.tree.map(lambda x: x.reshape(k * horizon, *x.shape[2:]), batch)
        return replay_add(replay, flat, valid.reshape(-1))

    def store_ready(replay: ReplayState, envs: EnvSlots, next_obs: jax.Array, done: jax.Array,
                    t_next: jax.Array) -> ReplayState:
        """Stores, per env, the transition that began ``n_step`` steps ago and, where the
        episode just ended, its last ``n_step - 1`` (shorter) ones; ``[N, n_step]`` masked rows."""
        n = config.n_step
        lag = jnp.arange(n, dtype=jnp.int32)
        starts = t_next[:, None] - n + lag[None]  # [N, n]; all of them stop at t_next
        valid = (starts >= 0) & ((lag == 0)[None] | done[:, None])
        starts = jnp.maximum(starts, 0)
        lengths = path_lengths(envs.task)  # [N, P]
        _, reach = jax.vmap(windows, in_axes=(0, 0, 0, 0, None))(
            envs.ep_pointers, lengths, starts, t_next, n
        )

        def lagged(x):  # the same value for every lag
            return jnp.broadcast_to(x[:, None], (n_envs, n, *x.shape[1:]))

        batch = Transition(
            obs=take_rows(envs.ep_obs, starts),
            action=take_rows(envs.ep_actions, starts),
            next_obs=take_rows(envs.ep_obs, starts + 1),
            paths=lagged(envs.task.paths),
            pointers=take_rows(envs.ep_pointers, starts),
            next_pointers=take_rows(envs.ep_pointers, starts + 1),
            steps=(t_next[:, None] - starts).astype(jnp.int8),
            reach_steps=reach,
            far_obs=lagged(next_obs) if multi_step_returns else None,
            far_pointers=lagged(envs.task.pointers) if multi_step_returns else None,
        )
        flat = jax.tree.map(lambda x: x.reshape(n_envs * n, *x.shape[2:]), batch)
        return replay_add(replay, flat, valid.reshape(-1))

    def step_at(
        state: TrainState, iteration: jax.Array, updates_from: jax.Array | int = 0
    ) -> tuple[TrainState, Metrics]:
        """One iteration; ``iteration`` (== ``state.iteration``) drives the ``lax.cond``s, so
        that under ``vmap(step_at, in_axes=(0, None, None))`` they stay conditionals. No update
        is taken before ``learning_starts`` env steps nor before iteration ``updates_from``."""
        keys = jax.random.split(state.key, 9)
        key_next, key_eps, key_act, key_rand, key_env, key_reset, key_her, key_upd, key_eval = keys
        envs = state.envs

        # 1. act
        eps = epsilon_at(state.iteration, config)
        q = task_q(state.params, envs.obs, envs.task)
        mask = allowed(envs.obs)
        explore = jax.random.uniform(key_eps, (n_envs,)) < eps
        random_action = uniform_action(key_rand, mask, n_envs)
        action = jnp.where(explore, random_action, policy.greedy(key_act, q, mask))

        # 2. env step and task progress
        next_obs, env_state, _, _, env_truncated, info = v_step(
            jax.random.split(key_env, n_envs), envs.env_state, action, train_params
        )
        letter = info["letter"].astype(jnp.int32)
        next_task = v_progress(envs.task, letter)
        success = v_satisfied(next_task)
        t_next = envs.t + 1
        done = success | (t_next >= horizon) | env_truncated.astype(bool)
        rows = jnp.arange(n_envs)
        t_slot = jnp.minimum(envs.t, horizon - 1)
        envs = envs.replace(
            ep_obs=envs.ep_obs.at[rows, t_slot + 1].set(next_obs),
            ep_actions=envs.ep_actions.at[rows, t_slot].set(action),
            ep_letters=envs.ep_letters.at[rows, t_slot].set(letter.astype(jnp.int8)),
            ep_pointers=envs.ep_pointers.at[rows, t_slot + 1].set(next_task.pointers),
            task=next_task,
        )
        replay = store_ready(state.replay, envs, next_obs, done, t_next)

        # 3. HER on episodes that just ended unsuccessfully
        if config.her:
            replay = store_her(replay, key_her, envs, done & ~success, t_next)

        # 4. reset finished envs
        key_reset_env, key_reset_task = jax.random.split(key_reset)
        reset_obs, reset_state = v_reset(jax.random.split(key_reset_env, n_envs), train_params)
        reset_task = jax.vmap(sample_level_task, in_axes=(0, None))(
            jax.random.split(key_reset_task, n_envs), state.level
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
                s, loss = update(s, key_batch)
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
            return evaluate(params, key_eval, eval_level, config.eval_episodes)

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

    def step(state: TrainState) -> tuple[TrainState, Metrics]:
        return step_at(state, state.iteration)

    multi_step = jax.vmap(step_at, in_axes=(0, None, None))

    def run(state: TrainState, num_iterations: int) -> tuple[TrainState, Metrics]:
        return jax.lax.scan(lambda s, _: step(s), state, None, length=num_iterations)

    def make_chunk(size: int, *, seeds: bool = False):
        def chunk(
            state: TrainState, num_iterations: jax.Array, updates_from: jax.Array | int = 0
        ) -> tuple[TrainState, Metrics]:
            def one_step(s: TrainState) -> tuple[TrainState, Metrics]:
                if seeds:
                    return multi_step(s, s.iteration[0], updates_from)
                return step_at(s, s.iteration, updates_from)

            def skip(s: TrainState) -> tuple[TrainState, Metrics]:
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

        return chunk

    def train(key: jax.Array) -> tuple[TrainState, Metrics]:
        return run(init(key), config.total_iterations)

    return Trainer(
        config=config,
        network=net,
        init=init,
        step=step,
        run=run,
        make_chunk=make_chunk,
        train=train,
        evaluate=evaluate,
        act=act,
        rollout=rollout,
        sample_level_task=sample_level_task,
        task_q=task_q,
    )

