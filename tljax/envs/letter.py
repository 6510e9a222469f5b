"""The Letter world (paper section 5): a wrapping 7x7 grid of letters and a reward region.

Layout (sampled inside jit from a key, uniform over valid layouts by rejection):

* ``num_letter_cells`` (16) cells hold ``num_letters`` (8) distinct letters, each letter on
  ``num_letter_cells // num_letters`` cells, one more for the first ``num_letter_cells %
  num_letters`` letters (two each by default; the paper says 16 cells, 8 letters, "some letter
  may appear twice", and this reading keeps every letter present).
* A shaded reward region, a ``reward_shape`` (2x2) block of letter-free cells, gives
  ``params.reward`` (+1) the first time the agent enters it in an episode.
* The agent starts on an empty cell outside the region.
* Validity: every letter cell, and the region, can be reached from the start without stepping
  on any letter cell (a letter cell may be the last cell of the path). Layouts that fail this are
  redrawn (about 9 in 10 draws pass with the defaults); under ``vmap`` only the refused lanes
  are (:mod:`tljax.envs.rejection`).
* The map wraps at the edges (a torus, as in LTL2Action's LetterEnv). There are no walls, so every
  move changes the cell, and entering a letter cell is an event even when the letter is the same
  as the one just left.

Observation ``uint8[H, W, num_letters + 2]``, egocentric: the map rolled so the agent is on the
centre cell ``(H // 2, W // 2)``. Channels: ``0..num_letters-1`` one per letter, then
``num_letters`` the reward region (cleared once collected, so the observation stays Markov), then
``num_letters + 1`` the agent (always the centre cell).

The episode never terminates on its own; it is truncated after ``params.max_steps`` steps.

Implementation note: the state keeps the map in the agent's frame (see :class:`LetterState`), so
a step is four static rolls picked by ``where`` and the observation a one-hot, with no gather:
under vmap this is what makes the world fast. ``reset`` samples a fresh layout (rejection, the
slow path) unless ``params.layout_pool`` holds pre-sampled initial states.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from tljax.envs import bitboard
from tljax.envs.grid import (
    absolute,
    centre_plane,
    draw_from_pool,
    egocentric,
    flood_fill,
    neighbours_any,
    select_by_action,
    shift_view,
)
from tljax.envs.rejection import rejection_sample
from tljax.envs.rendering import ascii_letter_cells, render_letter_cells
from tljax.envs.types import MOVES, NO_LETTER, Environment, move_offsets

EMPTY = -1  # code of a cell without a letter


class LetterLayout(struct.PyTreeNode):
    """A Letter-world layout (an initial state without the counters).

    Attributes:
        letters: int8[H, W], the letter index on each cell, -1 for none.
        reward_region: bool[H, W], the shaded cells.
        agent_start: int32[2], ``(row, col)`` of the start cell.
    """

    letters: jax.Array
    reward_region: jax.Array
    agent_start: jax.Array


class LetterState(struct.PyTreeNode):
    """State of one Letter-world episode.

    The map is kept in the agent's frame: ``cells`` is rolled so that the agent is on the centre
    cell ``(H // 2, W // 2)``. A move is then a static roll and the observation a one-hot of
    ``cells``, with no gather per step. :func:`letters_grid` and :func:`reward_region_grid` give
    the map in absolute ``(row, col)``.

    Attributes:
        cells: int8[H, W], agent frame: letter index ``0..L-1``, ``L`` (= num_letters) for a
            reward-region cell, -1 for an empty cell.
        position: int32[2], the agent's absolute ``(row, col)``.
        reward_collected: bool[], the region's reward was paid this episode.
        time: int32[], steps taken this episode.
    """

    cells: jax.Array
    position: jax.Array
    reward_collected: jax.Array
    time: jax.Array


class LetterParams(struct.PyTreeNode):
    """Traceable parameters of the Letter world.

    Attributes:
        max_steps: int32[], time limit (a truncation).
        reward: float32[], reward for first entering the reward region.
        layout_pool: optional :class:`LetterState` batch with a leading axis ``[pool_size]``: the
            initial states of pre-sampled layouts. When set, ``reset`` draws one of them (a
            gather) instead of sampling a fresh layout; build it with
            :meth:`LetterEnv.make_layout_pool`. A pool of one layout fixes the layout (the
            online phase's "one layout family").
    """

    max_steps: jax.Array
    reward: jax.Array
    layout_pool: LetterState | None = None


class LetterEnv(Environment[LetterParams, LetterState]):
    """The Letter world; the object holds only static sizes (all layout data is in the state).

    Args:
        height: rows of the map.
        width: columns of the map.
        num_letters: distinct letters.
        num_letter_cells: cells holding a letter (>= num_letters).
        reward_shape: ``(rows, cols)`` of the reward block.

    Raises:
        ValueError: naming the size that does not fit.
    """

    def __init__(
        self,
        height: int = 7,
        width: int = 7,
        num_letters: int = 8,
        num_letter_cells: int = 16,
        reward_shape: tuple[int, int] = (2, 2),
    ):
        if height < 3 or width < 3:
            raise ValueError(f"height and width must be >= 3, got height={height} width={width}")
        if num_letters < 1:
            raise ValueError(f"num_letters must be >= 1, got {num_letters}")
        if num_letter_cells < num_letters:
            raise ValueError(
                f"num_letter_cells={num_letter_cells} must be >= num_letters={num_letters}"
            )
        region_rows, region_cols = reward_shape
        if not (1 <= region_rows <= height and 1 <= region_cols <= width):
            raise ValueError(f"reward_shape={reward_shape} must fit in {height}x{width}")
        if num_letter_cells + region_rows * region_cols + 1 > height * width:
            raise ValueError(
                f"num_letter_cells={num_letter_cells} plus the reward region and the agent do not "
                f"fit in {height}x{width}"
            )
        self.height = height
        self.width = width
        self.num_letters = num_letters
        self.num_letter_cells = num_letter_cells
        self.reward_shape = (region_rows, region_cols)
        self.name = f"Letter-{height}x{width}"
        # Under vmap only the refused lanes are redrawn (same layouts as the plain loop). One
        # block size: each size compiles another copy of the draw (two sizes added 2.3 s to the
        # compile of a 2000-episode evaluation, one 0.5 s, for the same run time).
        self._sample_valid = rejection_sample(self._draw_layout, blocks=(16,))

    # ----------------------------------------------------------------------------------- params
    def default_params(self) -> LetterParams:
        return LetterParams(max_steps=jnp.int32(75), reward=jnp.float32(1.0))

    def observation_shape(self, params: LetterParams | None = None) -> tuple[int, int, int]:
        return (self.height, self.width, self.num_letters + 2)

    # ----------------------------------------------------------------------------------- layout
    def _draw_layout(self, key: jax.Array) -> tuple[LetterLayout, jax.Array]:
        """One unconditioned draw and whether it is valid."""
        height, width = self.height, self.width
        cells = height * width
        # One uniform draw, sliced (each jax.random call costs ~0.3 s of CPU compile time).
        flat = jax.random.uniform(key, (2 + 2 * cells,))
        size = jnp.asarray([height, width], jnp.int32)
        corner = jnp.minimum((flat[:2] * size).astype(jnp.int32), size - 1)
        cell_scores, agent_scores = flat[2 : 2 + cells], flat[2 + cells :].reshape(height, width)
        rows = jnp.arange(height, dtype=jnp.int32)
        cols = jnp.arange(width, dtype=jnp.int32)
        in_rows = (rows - corner[0]) % height < self.reward_shape[0]
        in_cols = (cols - corner[1]) % width < self.reward_shape[1]
        region = in_rows[:, None] & in_cols[None, :]
        # Letter cells: the num_letter_cells lowest random scores among non-region cells.
        scores = jnp.where(region.reshape(-1), 2.0, cell_scores)
        _, cells = jax.lax.top_k(-scores, self.num_letter_cells)
        # top_k returns cells in random order, so a fixed letter assignment is a random one.
        assignment = (jnp.arange(self.num_letter_cells) % self.num_letters).astype(jnp.int8)
        letters = (
            jnp.full((height * width,), EMPTY, jnp.int8).at[cells].set(assignment)
        ).reshape(height, width)
        free = (letters == EMPTY) & ~region
        agent_scores = jnp.where(free, agent_scores, 2.0)
        start_flat = jnp.argmin(agent_scores.reshape(-1)).astype(jnp.int32)
        start = jnp.stack([start_flat // width, start_flat % width]).astype(jnp.int32)
        layout = LetterLayout(letters=letters, reward_region=region, agent_start=start)
        return layout, letter_layout_valid(layout)

    def sample_layout(self, key: jax.Array) -> LetterLayout:
        """A layout drawn uniformly among valid ones (rejection, :mod:`tljax.envs.rejection`).

        Args:
            key: a PRNG key.

        Returns:
            A :class:`LetterLayout` (``letters`` int8[H, W], ``reward_region`` bool[H, W],
            ``agent_start`` int32[2]).
        """
        return self._sample_valid(key)

    def make_layout_pool(self, key: jax.Array, params: LetterParams, size: int) -> LetterParams:
        """``params`` with the initial states of ``size`` pre-sampled layouts, drawn by ``reset``.

        A pool pays off under ``vmap`` over many envs. For one env on the CPU it costs: XLA:CPU
        runs a loop body's kernels one after another, without its thread-pool scheduling, only
        while every buffer they touch holds at most 512 bytes; one Letter env stays under that
        (its observation is 490 bytes) until the pool holds more than 10 layouts, and then
        each step is about 4x slower (docs/results.md).

        Args:
            key: a PRNG key.
            params: parameters to extend.
            size: number of layouts in the pool (a power of two keeps the draw exactly uniform).

        Raises:
            ValueError: ``size`` < 1.
        """
        if size < 1:
            raise ValueError(f"pool size must be >= 1, got {size}")
        draw = jax.jit(jax.vmap(lambda k: self.state_from_layout(self.sample_layout(k))))
        return params.replace(layout_pool=draw(jax.random.split(key, size)))

    def state_from_layout(self, layout: LetterLayout) -> LetterState:
        """The initial state of ``layout`` (absolute layout -> agent-frame state)."""
        cells = jnp.where(layout.reward_region, jnp.int8(self.num_letters), layout.letters)
        start = layout.agent_start.astype(jnp.int32)
        return LetterState(
            cells=egocentric(cells.astype(jnp.int8), start),
            position=start,
            reward_collected=jnp.bool_(False),
            time=jnp.int32(0),
        )

    # ------------------------------------------------------------------------------ env methods
    def reset_state(self, key: jax.Array, params: LetterParams) -> LetterState:
        if params.layout_pool is None:
            return self.state_from_layout(self.sample_layout(key))
        return draw_from_pool(key, params.layout_pool)

    def step_state(self, key, state: LetterState, action, params: LetterParams):
        """One move; a traced action outside ``0..3`` acts as ``right``."""
        del key  # the dynamics are deterministic
        height, width = self.height, self.width
        centre_row, centre_col = height // 2, width // 2
        # Code of the cell each action enters: four static lookups around the centre.
        entered = select_by_action(
            jnp.stack(
                [
                    state.cells[(centre_row + dr) % height, (centre_col + dc) % width]
                    for dr, dc in MOVES
                ]
            ),
            action,
        ).astype(jnp.int32)
        is_letter = (entered >= 0) & (entered < self.num_letters)
        letter = jnp.where(is_letter, entered, NO_LETTER)  # every move changes cell (torus >= 3)
        entered_region = entered == self.num_letters
        paid = entered_region & ~state.reward_collected
        reward = jnp.where(paid, params.reward, jnp.float32(0.0)).astype(jnp.float32)
        offset = select_by_action(move_offsets(), action)
        size = jnp.asarray([height, width], jnp.int32)
        time = state.time + 1
        state = LetterState(
            cells=shift_view(state.cells, action),
            position=(state.position + offset) % size,
            reward_collected=state.reward_collected | entered_region,
            time=time,
        )
        terminated = jnp.bool_(False)
        truncated = time >= params.max_steps
        return state, reward, terminated, truncated, {"letter": letter.astype(jnp.int32)}

    def get_obs(self, state: LetterState, params: LetterParams) -> jax.Array:
        codes = state.cells[..., None]
        letter_planes = codes == jnp.arange(self.num_letters, dtype=jnp.int8)
        region_plane = (codes == self.num_letters) & ~state.reward_collected
        return jnp.concatenate(
            [
                letter_planes.astype(jnp.uint8),
                region_plane.astype(jnp.uint8),
                centre_plane(self.height, self.width),
            ],
            axis=-1,
        )

    def render(self, state: LetterState, params: LetterParams) -> jax.Array:
        return render_letter(state, self.num_letters)

    def render_ascii(self, state: LetterState, params: LetterParams) -> str:
        return ascii_letter(state, self.num_letters)


def letters_grid(state: LetterState, num_letters: int) -> jax.Array:
    """int8[H, W]: letter index per absolute cell, -1 for none."""
    cells = absolute(state.cells, state.position)
    return jnp.where(cells >= num_letters, jnp.int8(EMPTY), cells)


def reward_region_grid(state: LetterState, num_letters: int) -> jax.Array:
    """bool[H, W]: the reward region in absolute cells."""
    return absolute(state.cells, state.position) == num_letters


def letter_layout_valid(layout: LetterLayout) -> jax.Array:
    """bool[]: every letter cell and the whole reward region are reachable from the start.

    Reachable means along 4-neighbour moves on the wrapping map through letter-free cells, the
    last cell of the path excepted. The start must also be letter-free and outside the region.
    Maps up to 32 columns wide are filled as bit rows (:mod:`tljax.envs.bitboard`), wider ones
    as boolean grids; both give the same answer.
    """
    height, width = layout.letters.shape
    free = layout.letters == EMPTY
    start = (
        jnp.zeros((height, width), jnp.bool_)
        .at[layout.agent_start[0], layout.agent_start[1]]
        .set(True)
    )
    start_ok = (
        free[layout.agent_start[0], layout.agent_start[1]]
        & ~layout.reward_region[layout.agent_start[0], layout.agent_start[1]]
    )
    if width > bitboard.MAX_WIDTH:
        reached = flood_fill(start, free)
        touched = reached | neighbours_any(reached)
        letters_ok = jnp.all(free | touched)
        region_ok = jnp.all(~layout.reward_region | reached)
        return letters_ok & region_ok & start_ok
    free_bits = bitboard.to_bits(free)
    reached = bitboard.flood_fill_bits(bitboard.to_bits(start), free_bits, width)
    touched = reached | bitboard.neighbours_any_bits(reached, width)
    full = jnp.uint32((1 << width) - 1)
    letters_ok = jnp.all((~free_bits & ~touched & full) == 0)
    region_ok = jnp.all((bitboard.to_bits(layout.reward_region) & ~reached) == 0)
    return letters_ok & region_ok & start_ok


def render_letter(state: LetterState, num_letters: int) -> jax.Array:
    """uint8[H * CELL, W * CELL, 3]: a top-down picture of one Letter state (jittable; see
    :mod:`tljax.envs.rendering`)."""
    return render_letter_cells(
        letters_grid(state, num_letters), reward_region_grid(state, num_letters),
        state.reward_collected, state.position, num_letters,
    )  # fmt: skip


def ascii_letter(state: LetterState, num_letters: int) -> str:
    """Text picture of one (unbatched) Letter state, one line per row, then a status line."""
    return ascii_letter_cells(
        letters_grid(state, num_letters), reward_region_grid(state, num_letters),
        state.reward_collected, state.position, state.time,
    )  # fmt: skip
