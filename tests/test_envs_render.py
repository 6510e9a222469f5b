"""Rendering: jittable RGB pictures, ASCII pictures, and the episode-to-GIF script."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tljax.envs import RIGHT, LetterLayout, make
from tljax.envs.episode_gif import main
from tljax.envs.rendering import _AGENT, _REGION, CELL


def toy_state(env):
    letters = np.full((7, 7), -1, np.int8)
    letters[0, 1] = 0
    layout = LetterLayout(
        letters=jnp.asarray(letters),
        reward_region=jnp.zeros((7, 7), bool).at[5:7, 5:7].set(True),
        agent_start=jnp.asarray([0, 0], jnp.int32),
    )
    return env.state_from_layout(layout)


def test_letter_render_shows_agent_letters_and_region():
    env, params = make("Letter-7x7")
    state = toy_state(env)
    render = jax.jit(env.render)
    image = np.asarray(render(state, params))
    assert image.shape == (7 * CELL, 7 * CELL, 3) and image.dtype == np.uint8
    assert tuple(image[1, 1]) == _AGENT  # agent frame on cell (0, 0)
    assert tuple(image[5 * CELL + 2, 5 * CELL + 2]) == _REGION  # inside region cell (5, 5)
    letter_cell = image[:CELL, CELL : 2 * CELL]
    assert (letter_cell == 0).all(-1).any()  # the glyph of 'a' is drawn in black
    _, moved, *_ = env.step(jax.random.key(0), state, RIGHT, params)
    image2 = np.asarray(render(moved, params))
    assert tuple(image2[1, CELL + 1]) == _AGENT and tuple(image2[1, 1]) != _AGENT
    text = env.render_ascii(moved, params)
    assert text.splitlines()[0] == ".@....."  # the agent stands on 'a' at (0, 1)
    assert "on 'a'" in text and text.count("~") == 4


def test_maze_ascii_and_render():
    env, params = make("Maze-11x11")
    _, state = jax.jit(env.reset)(jax.random.key(2), params)
    text = env.render_ascii(state, params)
    rows = text.splitlines()[:11]
    assert rows[0] == "#" * 11 and rows[5][5] == "#"
    chars = "".join(rows)
    assert chars.count("@") == 1 and chars.count("X") == 1 and chars.count("y") == 1
    assert all(chars.count(c) == 1 for c in "abcdef")
    image = np.asarray(jax.jit(env.render)(state, params))
    assert image.shape == (11 * CELL, 11 * CELL, 3)
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 8  # walls, letters, keys, doors, agent


@pytest.mark.parametrize(
    "suffix", ["episode.gif", pytest.param("frames", marks=pytest.mark.slow)]
)
def test_render_script_writes_an_episode(tmp_path, capsys, suffix):
    pil_image = pytest.importorskip("PIL.Image")  # Pillow is in the experiments extra

    out = tmp_path / suffix
    assert main(["--env", "Letter-7x7", "--out", str(out), "--steps", "4", "--seed", "1"]) == 0
    assert "wrote 5 frames" in capsys.readouterr().out
    if suffix.endswith(".gif"):
        with pil_image.open(out) as gif:
            assert gif.n_frames == 5 and gif.size == (7 * CELL, 7 * CELL)
    else:
        assert sorted(p.name for p in out.iterdir())[0] == "frame_000.png"
        assert len(list(out.iterdir())) == 5
