"""Writes a random-policy episode of a tljax env as a GIF or PNG frames.

    python -m tljax.envs.episode_gif --env Letter-7x7 --out episode.gif
    python -m tljax.envs.episode_gif --env Maze-11x11 --out frames/ --steps 40 --seed 3 --ascii

An ``--out`` ending in ``.gif`` gets one animated GIF; anything else is a folder of
``frame_000.png``... Needs Pillow (the ``experiments`` extra).
"""

from __future__ import annotations

import argparse
import io
import os
import sys

import jax
import numpy as np

from tljax.envs.registry import make, registered_envs


def episode_frames(env_name: str, steps: int, seed: int) -> tuple[list[np.ndarray], list[str]]:
    """RGB frames and ASCII pictures of one random-policy episode (stops at its end).

    Args:
        env_name: a registered env name.
        steps: most steps to take.
        seed: PRNG seed for the layout and the actions.

    Returns:
        ``(frames, texts)``: uint8[H, W, 3] images and text pictures, initial state first.
    """
    env, params = make(env_name)
    key_reset, key_actions = jax.random.split(jax.random.key(seed))
    _, state = env.reset(key_reset, params)
    render = jax.jit(env.render)
    step = jax.jit(env.step)
    actions = np.asarray(jax.random.randint(key_actions, (steps,), 0, env.num_actions))
    frames = [np.asarray(render(state, params))]
    texts = [env.render_ascii(state, params)]
    for t, action in enumerate(actions):
        _, state, _, terminated, truncated, _ = step(
            jax.random.fold_in(key_actions, t), state, int(action), params
        )
        frames.append(np.asarray(render(state, params)))
        texts.append(env.render_ascii(state, params))
        if bool(terminated) or bool(truncated):
            break
    return frames, texts


def gif_bytes(frames: list[np.ndarray], frame_ms: int = 200) -> bytes:
    """An animated, looping GIF of uint8[H, W, 3] ``frames``; needs Pillow."""
    from PIL import Image

    images = [Image.fromarray(np.asarray(frame)) for frame in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:],
                   duration=frame_ms, loop=0)  # fmt: skip
    return buffer.getvalue()


def write_frames(frames: list[np.ndarray], out: str, frame_ms: int = 200) -> list[str]:
    """Saves ``frames`` to ``out`` (a ``.gif`` file or a folder of PNGs); returns the paths."""
    from PIL import Image

    if out.lower().endswith(".gif"):
        parent = os.path.dirname(out)
        if parent:
            os.makedirs(parent, exist_ok=True)
        with open(out, "wb") as file:
            file.write(gif_bytes(frames, frame_ms))
        return [out]
    images = [Image.fromarray(frame) for frame in frames]
    os.makedirs(out, exist_ok=True)
    paths = []
    for index, image in enumerate(images):
        path = os.path.join(out, f"frame_{index:03d}.png")
        image.save(path)
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(description="Render a random-policy episode.")
    parser.add_argument("--env", default="Letter-7x7", choices=registered_envs())
    parser.add_argument("--out", default="episode.gif", help="a .gif file or a folder for PNGs")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frame-ms", type=int, default=200)
    parser.add_argument("--ascii", action="store_true", help="also print each frame as text")
    args = parser.parse_args(argv)
    if args.steps < 0:
        parser.error("--steps must be >= 0")
    frames, texts = episode_frames(args.env, args.steps, args.seed)
    paths = write_frames(frames, args.out, args.frame_ms)
    if args.ascii:
        for index, text in enumerate(texts):
            print(f"-- frame {index}\n{text}")
    print(f"wrote {len(frames)} frames to {paths[0] if len(paths) == 1 else args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
