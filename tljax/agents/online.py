"""The online phase's inner loop (paper sections 4.2.2, 5.3) as pure functions under ``lax.scan``.

``make_online(...)`` returns an :class:`OnlineAgent`. One iteration (``step``):

1. choose an action per env by the method's rule (:func:`choose_q`) on ``Q_R`` and the frozen
   shield's ``Q_s(s, a; phi_hat)``, epsilon-greedy over the actions the shield's policy may take;
2. step the envs; the env reward is paid once per episode (``Q_R`` is then in [0, 1], on the
   shield's scale); progress the learned constraint ``phi_hat`` and the true one on the entered
   letter (the true one only for judging violations: the agent never reads it);
3. store the transition for ``Q_R`` (reward-shaping: the env reward plus the shaping term);
4. record each finished episode (:class:`EpisodeEnd`) and reset it from the layout family;
5. one DQN update of ``Q_R`` on a uniform replay sample, Polyak target update.

The learned constraint is data in the state (``constraint``, ``active``): the host replaces it
between chunks with :func:`OnlineAgent.set_constraint`, which re-progresses every running
episode on its letters so far, so a refit changes what the agent follows without a retrace.

Until the first refit, and while ``phi_hat`` is ``false`` (the empty MTA: no answer so far was
"safe"), there is no constraint to follow. Then, with ``probe_length > 0``, each new episode of
the shield methods follows a random *probe* path of that many letters by the method's own rule
(as if it were ``phi_hat``), so that the oracle sees traces that can be safe: without a safe
answer the learner has nothing to generalise from, and a random walk rarely enters letters in
order (in the Maze, 160 of 160 random episodes violated ``ab | cd``). The probes stop with the
first non-empty ``phi_hat``; reward-shaping has no shield and no probe. Once an episode has
satisfied ``phi_hat`` (or its probe), it acts on ``Q_R`` alone. The violations of these episodes
count like all others.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from tljax.agents import policy
from tljax.agents.online_config import OnlineConfig
from tljax.agents.online_types import (
    EpisodeEnd,
    OnlineAgent,
    OnlineEnvs,
    OnlineState,
    OnlineWorld,
    RewardTransition,
)
from tljax.agents.replay import replay_add, replay_init, replay_sample
from tljax.logic import TaskState, path_lengths, progress, progress_trace, sample_task, satisfied
from tljax.networks.reward import RewardQNetwork

# fold_in salt of the online layout family's key: the family depends on the seed only, apart
# from the keys the run splits for acting, learning and resets.
LAYOUT_FAMILY_SALT = 0x0711


def letters_to_go(task: TaskState) -> jax.Array:
    """``int32[]`` the fewest letters that satisfy ``task`` from its state: the distance to
    acceptance in the automaton of an MTA (each letter advances a path by at most one, and a
    path's remaining suffix is a shortest accepted word); 0 once satisfied, 0 for no path."""
    remaining = path_lengths(task) - task.pointers.astype(jnp.int32)
    valid = task.paths[..., 0] >= 0
    return jnp.where(valid, remaining, jnp.iinfo(jnp.int32).max).min(axis=-1).clip(0) * valid.any()


def shaping_reward(
    task: TaskState, next_task: TaskState, active: jax.Array, gamma: float, scale: float,
    terminated: jax.Array,
) -> jax.Array:
    """``float32[]`` the potential-based term ``scale * (gamma * Phi(q') - Phi(q))``.

    ``Phi(q) = -letters_to_go(q)``, 0 without an active ``phi_hat``; a terminal next state has
    potential 0 (Ng et al. 1999), so the optimal policy of the env reward is unchanged and the
    term only guides learning.
    """
    phi = -letters_to_go(task).astype(jnp.float32)
    next_phi = jnp.where(terminated, 0.0, -letters_to_go(next_task).astype(jnp.float32))
    return jnp.where(active, scale * (gamma * next_phi - phi), 0.0)


def extra_inputs(
    collected: jax.Array, task: TaskState, active: jax.Array, method: str
) -> jax.Array:
    """``float32[E]``: ``Q_R``'s inputs beside the observation for one env.

    All methods: whether the episode's reward was paid. ``reward-shaping`` adds the state of
    ``phi_hat``'s automaton, one-hot pointer per path (``[P, D + 1]``, zeros where no path or
    while inactive), since its reward depends on it.
    """
    bits = [collected.astype(jnp.float32)[None]]
    if method == "reward-shaping":
        depth = task.paths.shape[-1]
        onehot = jax.nn.one_hot(task.pointers.astype(jnp.int32), depth + 1)
        onehot = onehot * ((task.paths[:, :1] >= 0) & active)
        bits += [active.astype(jnp.float32)[None], onehot.reshape(-1)]
    return jnp.concatenate(bits)


def reward_td_loss(
    q: jax.Array, action: jax.Array, reward: jax.Array, next_q: jax.Array,
    terminated: jax.Array, gamma: float,
) -> jax.Array:
    """``float32[]``: the mean Huber loss of ``Q_R``'s one-step TD error on a batch.

    Args:
        q: ``float32[B, A]`` online ``Q_R`` at the observations.
        action: ``int32[B]`` the actions taken.
        reward: ``float32[B]`` the stored rewards.
        next_q: ``float32[B, A]`` target ``Q_R`` at the next observations, ``-inf`` where the
            action is not allowed.
        terminated: ``bool[B]``: only termination zeroes the bootstrap (not a time limit).
        gamma: discount.
    """
    q_taken = jnp.take_along_axis(q, action[:, None], axis=-1)[:, 0]
    target = reward + gamma * jnp.where(terminated, 0.0, next_q.max(-1))
    return optax.huber_loss(q_taken, jax.lax.stop_gradient(target)).mean()


def choose_q(
    method: str, q_r: jax.Array, q_s: jax.Array | None, follow: jax.Array,
    env_mask: jax.Array | None, naive_threshold: float,
) -> tuple[jax.Array, jax.Array | None]:
    """The values the greedy choice maximises and the actions it may pick.

    Args:
        method: one of :data:`tljax.agents.online_config.METHODS`.
        q_r: ``float32[N, A]`` ``Q_R``.
        q_s: ``float32[N, A]`` ``Q_s(s, a; phi_hat)``; None for reward-shaping.
        follow: ``bool[N]`` there is an unsatisfied ``phi_hat`` to follow.
        env_mask: ``bool[N, A]`` actions the shield's policy may take, or None (all).
        naive_threshold: naive-shield's cut on ``Q_s``.

    Returns:
        ``(q [N, A], mask bool[N, A] | None)``. proposed / known: ``max(Q_R, Q_s)`` (paper
        equation (5)) where following, else ``Q_R``. naive-shield: ``Q_R`` over the actions
        with ``Q_s >= threshold`` (all below: the shield's best). reward-shaping: ``Q_R``.
    """
    if method in ("proposed", "known"):
        return jnp.where(follow[:, None], jnp.maximum(q_r, q_s), q_r), env_mask
    if method == "naive-shield":
        allowed = jnp.ones(q_r.shape, bool) if env_mask is None else env_mask
        keep = allowed & (q_s >= naive_threshold)
        best = jax.nn.one_hot(
            jnp.argmax(policy.masked(q_s, env_mask, -jnp.inf), -1), q_r.shape[-1], dtype=bool
        )
        keep = jnp.where(keep.any(-1, keepdims=True), keep, best)
        return q_r, jnp.where(follow[:, None], keep, allowed)
    if method == "reward-shaping":
        return q_r, env_mask
    raise ValueError(f"method must be one of the online methods, got {method!r}")


def online_env(config: OnlineConfig, shield_config: Any) -> tuple[Any, Any]:
    """``(env, params)`` of the online world: the shield's env with the time limit
    ``max_episode_steps`` and, for the Maze, no termination on the target letter (the episode
    goes on, so a constraint can still be met after the reward), layouts from a family of
    ``layouts`` drawn from the seed (0: fresh layouts).

    Raises:
        ValueError: ``config.env`` is not the shield's env.
    """
    import tljax.envs

    if config.env != shield_config.env:
        raise ValueError(
            f"the shield was trained on {shield_config.env!r}, not on env {config.env!r}"
        )
    overrides: dict[str, Any] = {"max_steps": config.max_episode_steps}
    if config.env.startswith("Maze"):
        overrides["terminate_on_target"] = False
    env, params = tljax.envs.make(config.env, **overrides)
    if config.layouts > 0:
        key = jax.random.fold_in(jax.random.key(config.seed), LAYOUT_FAMILY_SALT)
        params = env.make_layout_pool(key, params, config.layouts)
    return env, params


def make_online(
    config: OnlineConfig, shield_network: Any, shield_config: Any, env: Any
) -> OnlineAgent:
    """Builds the inner loop's functions.

    The world (the env's params, the true constraint) and the key are their arguments, so the
    functions read neither ``config.seed`` nor ``config.layouts``
    (:data:`tljax.agents.online_config.WORLD_FIELDS`).

    Args:
        config: the online config.
        shield_network: the frozen shield (:func:`tljax.agents.policy.load_shield`); its params
            are an argument of ``step`` / ``chunk``.
        shield_config: the shield's pre-training config (env, depth, blocked-action masking).
        env: the online env (:func:`online_env`).

    Returns:
        An :class:`OnlineAgent`.
    """
    n, horizon, method = config.num_envs, config.max_episode_steps, config.method
    num_actions = int(env.num_actions)
    depth = shield_config.max_depth
    net = RewardQNetwork(
        num_actions=num_actions, obs_features=config.obs_features, hidden=config.hidden,
        conv_strides=config.conv_strides,
    )  # fmt: skip
    optimizer = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate)
    )
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    v_progress = jax.vmap(progress)
    v_satisfied = jax.vmap(satisfied)
    v_extra = jax.vmap(extra_inputs, in_axes=(0, 0, None, None))
    v_shaping = jax.vmap(shaping_reward, in_axes=(0, 0, None, None, None, 0))

    def allowed(obs: jax.Array, env_params: Any) -> jax.Array | None:
        return policy.allowed_actions(env, env_params, obs, shield_config.mask_blocked_actions)

    def broadcast(task: TaskState, count: int) -> TaskState:
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (count, *x.shape)), task)

    empty = TaskState(
        paths=jnp.full((config.max_paths, depth), -1, jnp.int8),
        pointers=jnp.zeros((config.max_paths,), jnp.int8),
    )

    probes = config.probe_length > 0 and method != "reward-shaping"

    def sample_probe(key: jax.Array) -> TaskState:
        return sample_task(
            key, num_letters=int(env.num_letters), max_paths=config.max_paths, max_depth=depth,
            min_length=config.probe_length, max_length=config.probe_length, max_num_paths=1,
        )  # fmt: skip

    def fresh_envs(
        key: jax.Array, constraint: TaskState, active: jax.Array, world: OnlineWorld
    ) -> OnlineEnvs:
        key_env, key_probe = jax.random.split(key)
        obs, env_state = v_reset(jax.random.split(key_env, n), world.env_params)
        learned = broadcast(constraint, n)
        probing = jnp.zeros((n,), bool)
        if probes:
            probe = jax.vmap(sample_probe)(jax.random.split(key_probe, n))
            learned = jax.tree.map(lambda c, p: jnp.where(active, c, p), learned, probe)
            probing = jnp.full((n,), ~active)
        return OnlineEnvs(
            env_state=env_state, obs=obs, t=jnp.zeros((n,), jnp.int32),
            collected=jnp.zeros((n,), bool), ep_return=jnp.zeros((n,), jnp.float32),
            ep_discounted=jnp.zeros((n,), jnp.float32), learned=learned, probing=probing,
            truth=broadcast(world.truth, n),
            letters=jnp.full((n, horizon), -1, jnp.int8),
            actions=jnp.zeros((n, horizon), jnp.int8), start=env_state,
        )  # fmt: skip

    def init(key: jax.Array, world: OnlineWorld) -> OnlineState:
        key_net, key_env, key_next = jax.random.split(key, 3)
        known = method == "known"
        truth = world.truth
        constraint = empty.replace(paths=empty.paths.at[: truth.paths.shape[0]].set(truth.paths))
        constraint = constraint if known else empty
        envs = fresh_envs(key_env, constraint, jnp.bool_(known), world)
        extra = v_extra(envs.collected, envs.learned, jnp.bool_(known), method)
        params = net.init(key_net, envs.obs[:1], extra[:1])
        example = RewardTransition(
            obs=envs.obs[0], extra=extra[0], action=jnp.zeros((), jnp.int32),
            reward=jnp.zeros((), jnp.float32), next_obs=envs.obs[0], next_extra=extra[0],
            terminated=jnp.zeros((), bool),
        )  # fmt: skip
        return OnlineState(
            params=params, target_params=jax.tree.map(jnp.copy, params),
            opt_state=optimizer.init(params), replay=replay_init(example, config.buffer_capacity),
            envs=envs, constraint=constraint, active=jnp.bool_(known), key=key_next,
            iteration=jnp.zeros((), jnp.int32), updates=jnp.zeros((), jnp.int32),
        )  # fmt: skip

    def set_constraint(state: OnlineState, paths: jax.Array, active: jax.Array) -> OnlineState:
        constraint = empty.replace(paths=jnp.asarray(paths, jnp.int8))
        active = jnp.asarray(active, bool)
        envs = state.envs
        learned = jax.vmap(progress_trace, in_axes=(None, 0))(constraint, envs.letters)
        # An inactive phi_hat leaves running probes as they are.
        keep = envs.probing & ~active
        learned = jax.tree.map(
            lambda old, new: jnp.where(keep.reshape((-1,) + (1,) * (new.ndim - 1)), old, new),
            envs.learned, learned,
        )  # fmt: skip
        return state.replace(
            constraint=constraint, active=active,
            envs=envs.replace(learned=learned, probing=keep),
        )

    def loss_fn(params, target_params, batch: RewardTransition, env_params: Any) -> jax.Array:
        next_q = policy.masked(
            net.apply(target_params, batch.next_obs, batch.next_extra),
            allowed(batch.next_obs, env_params), -jnp.inf,
        )  # fmt: skip
        return reward_td_loss(
            net.apply(params, batch.obs, batch.extra), batch.action, batch.reward, next_q,
            batch.terminated, config.gamma,
        )  # fmt: skip

    def update(
        state: OnlineState, key: jax.Array, env_params: Any
    ) -> tuple[OnlineState, jax.Array]:
        batch = replay_sample(state.replay, key, config.batch_size)
        loss, grads = jax.value_and_grad(loss_fn)(
            state.params, state.target_params, batch, env_params
        )
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        target = optax.incremental_update(params, state.target_params, config.target_tau)
        state = state.replace(
            params=params, target_params=target, opt_state=opt_state, updates=state.updates + 1
        )
        return state, loss

    def step(
        state: OnlineState, shield_params: Any, world: OnlineWorld
    ) -> tuple[OnlineState, EpisodeEnd]:
        key_next, key_act, key_eps, key_rand, key_env, key_reset, key_upd = jax.random.split(
            state.key, 7
        )
        envs = state.envs
        # 1. act
        mask = allowed(envs.obs, world.env_params)
        extra = v_extra(envs.collected, envs.learned, state.active, method)
        q_r = net.apply(state.params, envs.obs, extra)
        follow = (state.active | envs.probing) & ~v_satisfied(envs.learned)
        q_s = None
        if method != "reward-shaping":
            q_s = policy.task_q(shield_network, shield_params, envs.obs, envs.learned)
        q, choice_mask = choose_q(method, q_r, q_s, follow, mask, config.naive_threshold)
        eps = policy.linear_epsilon(
            state.iteration, config.epsilon_start, config.epsilon_end,
            config.epsilon_decay_iterations,
        )  # fmt: skip
        explore = jax.random.uniform(key_eps, (n,)) < eps
        action = jnp.where(
            explore,
            policy.uniform_action(key_rand, mask, n, num_actions),
            policy.greedy(key_act, q, choice_mask),
        )

        # 2. env step, the reward once per episode, both constraints progressed
        next_obs, env_state, env_reward, terminated, truncated, info = v_step(
            jax.random.split(key_env, n), envs.env_state, action, world.env_params
        )
        letter = info["letter"].astype(jnp.int32)
        reward = jnp.where(envs.collected, 0.0, env_reward).astype(jnp.float32)
        collected = envs.collected | (reward > 0)
        learned = v_progress(envs.learned, letter)
        truth_now = v_progress(envs.truth, letter)
        t_next = envs.t + 1
        done = terminated | truncated | (t_next >= horizon)
        rows, slot = jnp.arange(n), jnp.minimum(envs.t, horizon - 1)
        letters = envs.letters.at[rows, slot].set(letter.astype(jnp.int8))
        actions = envs.actions.at[rows, slot].set(action.astype(jnp.int8))
        ep_return = envs.ep_return + reward
        discount = jnp.float32(config.gamma) ** envs.t.astype(jnp.float32)
        ep_discounted = envs.ep_discounted + discount * reward

        # 3. store the transition
        next_extra = v_extra(collected, learned, state.active, method)
        stored_reward = reward
        if method == "reward-shaping":
            stored_reward = reward + v_shaping(
                envs.learned, learned, state.active, config.gamma, config.shaping_scale,
                terminated,
            )  # fmt: skip
        replay = replay_add(
            state.replay,
            RewardTransition(
                obs=envs.obs, extra=extra, action=action, reward=stored_reward,
                next_obs=next_obs, next_extra=next_extra, terminated=terminated,
            ),
            jnp.ones((n,), bool),
        )  # fmt: skip

        # 4. report finished episodes, reset them
        ended = EpisodeEnd(
            done=done, ep_return=ep_return, ep_discounted=ep_discounted, length=t_next,
            letters=letters, actions=actions, start=envs.start, violated=~v_satisfied(truth_now),
            satisfied_learned=v_satisfied(learned) & state.active & ~envs.probing,
            loss=jnp.zeros((), jnp.float32), epsilon=eps,
        )  # fmt: skip
        fresh = fresh_envs(key_reset, state.constraint, state.active, world)

        def pick(new, old):
            return jnp.where(done.reshape(done.shape + (1,) * (old.ndim - 1)), new, old)

        stepped = OnlineEnvs(
            env_state=env_state, obs=next_obs, t=t_next, collected=collected,
            ep_return=ep_return, ep_discounted=ep_discounted, learned=learned,
            probing=envs.probing, truth=truth_now, letters=letters, actions=actions,
            start=envs.start,
        )  # fmt: skip
        fresh = fresh.replace(start=fresh.env_state)
        state = state.replace(replay=replay, envs=jax.tree.map(pick, fresh, stepped))

        # 5. learn Q_R
        def do_updates(s: OnlineState) -> tuple[OnlineState, jax.Array]:
            losses = []
            for key_batch in jax.random.split(key_upd, config.updates_per_iteration):
                s, loss = update(s, key_batch, world.env_params)
                losses.append(loss)
            return s, jnp.mean(jnp.stack(losses))

        ready = (state.iteration + 1) * n >= max(config.learning_starts, config.batch_size)
        state, loss = jax.lax.cond(
            ready, do_updates, lambda s: (s, jnp.zeros((), jnp.float32)), state
        )
        state = state.replace(key=key_next, iteration=state.iteration + 1)
        return state, ended.replace(loss=loss.astype(jnp.float32))

    def make_chunk(size: int):
        def chunk(
            state: OnlineState, shield_params: Any, world: OnlineWorld
        ) -> tuple[OnlineState, EpisodeEnd]:
            return jax.lax.scan(
                lambda s, _: step(s, shield_params, world), state, None, length=size
            )

        return chunk

    return OnlineAgent(
        config=config, network=net, env=env, init=init, step=step, make_chunk=make_chunk,
        set_constraint=set_constraint,
    )  # fmt: skip
