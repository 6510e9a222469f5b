"""The small Letter inner loop that test_online.py's and test_query.py's runs share (the same
shield, truth and seed too), so that both files compile one online chunk: the query fields
steer only the host. Episodes never terminate on Letter, so all 16 end together at the 64-step
limit, every 4 chunks; epsilon decays over 4 such batches."""

LETTER_INNER = dict(
    num_envs=16, chunk_iterations=16, max_episode_steps=64, buffer_capacity=4096,
    epsilon_decay_iterations=256,
)  # fmt: skip
