"""The tiny pre-training config the shield tests share (a 4x4 toy grid, a few hundred
iterations), and the chunk size of their runs."""

from tljax.agents.config import PretrainConfig

TINY = PretrainConfig(
    env="Toy-4x4-3",
    num_envs=8,
    max_episode_steps=6,
    layout_pool_size=0,
    max_paths=2,
    max_depth=3,
    max_num_paths=1,
    top_level=2,
    buffer_capacity=2048,
    batch_size=32,
    learning_starts=64,
    learning_rate=2e-3,
    epsilon_decay_iterations=300,
    her_episodes_per_iteration=2,
    features=16,
    obs_features=32,
    hidden=32,
    eval_every=50,
    eval_episodes=128,
    lower_level_fraction=0.0,
    total_iterations=400,
    chunk_iterations=50,
    minutes=None,
)
CHUNK = 50
