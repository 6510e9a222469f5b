"""Pictures of Letter and Maze states: jittable RGB images and ASCII text for terminals.

The RGB image is top-down and absolute (not egocentric), ``CELL`` pixels per cell: letters as
coloured cells with a 3x5 glyph (``A``.. ``L``; later letters get a colour only), the reward region
light green (grey-green once collected), walls grey, keys gold with their number, locked doors
brown with their number, the agent a red frame around its cell (so the cell under it stays
visible). The functions here draw cell arrays; ``letter.render_letter`` and ``maze.render_maze``
(and their ``ascii_*``) hand them a state's cells, so this module imports no env.

ASCII legend: ``.`` empty, ``#`` wall, ``a``.. letters, ``~`` reward region (``,`` once
collected), ``x``/``y`` keys 0/1, ``X``/``Y`` the doors they open, ``@`` the agent.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tljax.envs.cells import EMPTY, FIRST_LETTER, NUM_DOORS, WALL, door_code, key_code

CELL = 16  # pixels per cell side

_FONT = {
    "A": (".#.", "#.#", "###", "#.#", "#.#"),
    "B": ("##.", "#.#", "##.", "#.#", "##."),
    "C": (".##", "#..", "#..", "#..", ".##"),
    "D": ("##.", "#.#", "#.#", "#.#", "##."),
    "E": ("###", "#..", "##.", "#..", "###"),
    "F": ("###", "#..", "##.", "#..", "#.."),
    "G": (".##", "#..", "#.#", "#.#", ".##"),
    "H": ("#.#", "#.#", "###", "#.#", "#.#"),
    "I": ("###", ".#.", ".#.", ".#.", "###"),
    "J": ("..#", "..#", "..#", "#.#", ".#."),
    "K": ("#.#", "#.#", "##.", "#.#", "#.#"),
    "L": ("#..", "#..", "#..", "#..", "###"),
    "1": (".#.", "##.", ".#.", ".#.", "###"),
    "2": ("##.", "..#", ".#.", "#..", "###"),
}
_LETTER_GLYPHS = "ABCDEFGHIJKL"
_GLYPH_ORDER = _LETTER_GLYPHS + "12"

_PALETTE = np.array(
    [
        (230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48),
        (145, 30, 180), (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212),
        (0, 128, 128), (220, 190, 255),
    ],
    np.uint8,
)  # fmt: skip
_BACKGROUND = (255, 255, 255)
_REGION = (190, 240, 190)
_REGION_USED = (215, 225, 215)
_WALL = (110, 110, 110)
_KEY = (230, 190, 40)
_DOOR = (140, 90, 40)
_AGENT = (220, 0, 0)
_GRIDLINE = 0.85  # brightness factor of cell borders


def _glyph_masks() -> np.ndarray:
    """bool[num_glyphs + 1, CELL, CELL]; the last mask is empty (no glyph)."""
    masks = np.zeros((len(_GLYPH_ORDER) + 1, CELL, CELL), bool)
    scale, top, left = 2, (CELL - 10) // 2, (CELL - 6) // 2
    for index, char in enumerate(_GLYPH_ORDER):
        bitmap = np.array([[c == "#" for c in row] for row in _FONT[char]], bool)
        big = np.kron(bitmap, np.ones((scale, scale), bool))
        masks[index, top : top + big.shape[0], left : left + big.shape[1]] = True & big
    return masks


def _letter_colours(num_letters: int) -> np.ndarray:
    """uint8[num_letters, 3], cycling the palette."""
    return _PALETTE[np.arange(num_letters) % len(_PALETTE)]


def _compose(colours: jax.Array, glyphs: jax.Array, position: jax.Array) -> jax.Array:
    """Paints cells ``colours`` uint8[H, W, 3], glyph ids int32[H, W] and the agent frame."""
    height, width = glyphs.shape
    masks = jnp.asarray(_glyph_masks())
    no_glyph = masks.shape[0] - 1
    glyph_mask = masks[jnp.where(glyphs < 0, no_glyph, glyphs)]  # [H, W, CELL, CELL]
    pixel = jnp.arange(CELL)
    border = (pixel == 0) | (pixel == CELL - 1)
    border_mask = border[:, None] | border[None, :]  # [CELL, CELL]
    frame = (pixel < 3) | (pixel >= CELL - 3)
    frame_mask = frame[:, None] | frame[None, :]
    is_agent = (jnp.arange(height)[:, None] == position[0]) & (
        jnp.arange(width)[None, :] == position[1]
    )
    base = jnp.broadcast_to(
        colours[:, :, None, None, :].astype(jnp.float32), (height, width, CELL, CELL, 3)
    )
    shaded = jnp.where(border_mask[None, None, :, :, None], base * _GRIDLINE, base)
    with_glyph = jnp.where(glyph_mask[..., None], 0.0, shaded)
    agent = is_agent[:, :, None, None] & frame_mask[None, None]
    image = jnp.where(agent[..., None], jnp.asarray(_AGENT, jnp.float32), with_glyph)
    # [H, W, CELL, CELL, 3] -> [H * CELL, W * CELL, 3]
    image = image.transpose(0, 2, 1, 3, 4).reshape(height * CELL, width * CELL, 3)
    return image.astype(jnp.uint8)


def render_letter_cells(letters: jax.Array, region: jax.Array, collected: jax.Array,
                        position: jax.Array, num_letters: int) -> jax.Array:
    """uint8[H * CELL, W * CELL, 3]: a top-down picture of a Letter world (jittable).

    Args:
        letters: int[H, W], the letter index of each cell, -1 for none.
        region: bool[H, W], the reward region.
        collected: bool[], whether its reward was collected.
        position: int32[2], the agent's ``(row, col)``.
        num_letters: the env's letter count.
    """
    colours = jnp.asarray(_letter_colours(num_letters))
    letters = letters.astype(jnp.int32)
    region_colour = jnp.where(
        collected, jnp.asarray(_REGION_USED, jnp.uint8), jnp.asarray(_REGION, jnp.uint8)
    )
    background = jnp.where(region[..., None], region_colour, jnp.asarray(_BACKGROUND, jnp.uint8))
    cell = jnp.where((letters >= 0)[..., None], colours[jnp.clip(letters, 0)], background)
    glyphs = jnp.where((letters >= 0) & (letters < len(_LETTER_GLYPHS)), letters, -1)
    return _compose(cell, glyphs, position)


def render_maze_cells(grid: jax.Array, position: jax.Array, num_letters: int) -> jax.Array:
    """uint8[H * CELL, W * CELL, 3]: a top-down picture of a Maze world (jittable).

    Args:
        grid: int[H, W], absolute cell codes (:mod:`tljax.envs.cells`).
        position: int32[2], the agent's ``(row, col)``.
        num_letters: the env's letter count.
    """
    grid = grid.astype(jnp.int32)
    colours = jnp.asarray(_letter_colours(num_letters))
    letter = grid - FIRST_LETTER
    is_letter = (letter >= 0) & (letter < num_letters)
    first_key, first_door = key_code(num_letters, 0), door_code(num_letters, 0)
    is_key = (grid >= first_key) & (grid < first_door)
    is_door = grid >= first_door
    table = jnp.asarray([_BACKGROUND, _WALL], jnp.uint8)
    cell = table[jnp.clip(grid, EMPTY, WALL)]
    cell = jnp.where(is_letter[..., None], colours[jnp.clip(letter, 0, num_letters - 1)], cell)
    cell = jnp.where(is_key[..., None], jnp.asarray(_KEY, jnp.uint8), cell)
    cell = jnp.where(is_door[..., None], jnp.asarray(_DOOR, jnp.uint8), cell)
    digit = _GLYPH_ORDER.index("1")
    glyphs = jnp.where(is_letter & (letter < len(_LETTER_GLYPHS)), letter, -1)
    glyphs = jnp.where(is_key, digit + grid - first_key, glyphs)
    glyphs = jnp.where(is_door, digit + grid - first_door, glyphs)
    return _compose(cell, glyphs, position)


def _letter_char(index: int) -> str:
    return chr(ord("a") + index)


def ascii_letter_cells(letters: jax.Array, region: jax.Array, collected: jax.Array,
                       position: jax.Array, time: jax.Array) -> str:
    """Text picture of a Letter world (host only); arguments as :func:`render_letter_cells`
    (the letters are drawn by index), plus the step count ``time``."""
    letters, region = np.asarray(letters), np.asarray(region)
    collected = bool(collected)
    row, col = (int(v) for v in np.asarray(position))
    lines = []
    for r in range(letters.shape[0]):
        chars = []
        for c in range(letters.shape[1]):
            if (r, c) == (row, col):
                chars.append("@")
            elif letters[r, c] >= 0:
                chars.append(_letter_char(int(letters[r, c])))
            elif region[r, c]:
                chars.append("," if collected else "~")
            else:
                chars.append(".")
        lines.append("".join(chars))
    under = int(letters[row, col])
    lines.append(
        f"agent (row {row}, col {col})"
        + (f" on '{_letter_char(under)}'" if under >= 0 else "")
        + f", t={int(time)}"
    )
    return "\n".join(lines)


def ascii_maze_cells(grid: jax.Array, position: jax.Array, held_keys: jax.Array,
                     time: jax.Array, num_letters: int) -> str:
    """Text picture of a Maze world (host only); arguments as :func:`render_maze_cells`, plus
    the keys held (bool[NUM_DOORS]) and the step count ``time``."""
    grid = np.asarray(grid).astype(int)
    row, col = (int(v) for v in np.asarray(position))
    first_key, first_door = key_code(num_letters, 0), door_code(num_letters, 0)
    key_chars, door_chars = "xy", "XY"
    lines = []
    for r in range(grid.shape[0]):
        chars = []
        for c in range(grid.shape[1]):
            code = grid[r, c]
            if (r, c) == (row, col):
                chars.append("@")
            elif code == WALL:
                chars.append("#")
            elif FIRST_LETTER <= code < first_key:
                chars.append(_letter_char(code - FIRST_LETTER))
            elif first_key <= code < first_door:
                chars.append(key_chars[code - first_key])
            elif code >= first_door:
                chars.append(door_chars[code - first_door])
            else:
                chars.append(".")
        lines.append("".join(chars))
    held = [key_chars[k] for k in range(NUM_DOORS) if bool(np.asarray(held_keys)[k])]
    under = grid[row, col]
    on_letter = FIRST_LETTER <= under < first_key
    lines.append(
        f"agent (row {row}, col {col})"
        + (f" on '{_letter_char(under - FIRST_LETTER)}'" if on_letter else "")
        + f", holding [{','.join(held)}], t={int(time)}"
    )
    return "\n".join(lines)
