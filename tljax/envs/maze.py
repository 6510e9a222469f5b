"""The Maze world (paper section 5): four rooms, two locked doors, keys and six letters.

Geometry (``Maze-11x11``, ``room_size=4``): an ``(2 * room_size + 3)``-square grid with an outer
wall and a wall cross through the middle row and column, leaving four ``room_size x room_size``
rooms in a 2x2 arrangement (0 top-left, 1 top-right, 2 bottom-left, 3 bottom-right). Each pair of
neighbouring rooms is joined by one corridor: a one-cell gap at a random place along the wall
between them (corridor 0 joins rooms 0-1, 1 joins 2-3, 2 joins 0-2, 3 joins 1-3; the centre of the
cross is always wall).

Layout, sampled inside jit with no rejection (every draw is solvable by construction):

* Two of the four corridors, chosen at random, are closed by locked doors 0 and 1.
* Key ``k`` opens door ``k``. One key (chosen at random) lies in a room the agent can reach with
  both doors closed; the other anywhere. Any single door touches the initially reachable rooms and
  opening it joins all four rooms, so each key is reachable without passing its own door and the
  whole maze is reachable: solvable. ``maze_layout_solvable`` checks this by staged flood fill.
* Six letters: one in each room, the remaining two in random rooms, then shuffled among letters.
* The agent starts in a uniformly random room. Letters, keys and the agent are on distinct cells.

Dynamics: moving into a wall, or into a locked door without its key, leaves the agent in place
(no letter event); :meth:`MazeEnv.action_mask` reads off an observation which moves do not.
Stepping on a key picks it up (the cell empties). Moving into a door while holding its key opens
it and moves the agent onto the doorway in the same step; the key stays held.
Letters stay on the map. Env reward: ``1.0`` on entering the letter ``params.target_letter``, and
the episode terminates then when ``params.terminate_on_target``; otherwise it is truncated after
``params.max_steps`` steps (``truncated`` is False on a terminating step).

Observation ``uint8[H, W, num_letters + 8]``, the whole grid rolled so that the agent is on the
centre cell (the outer wall shows where the map ends). Channels: 0 wall, ``1..num_letters`` the
letters, then key 0, key 1 (on the map), door 0, door 1 (locked), held key 0, held key 1 (whole
planes of ones while held), agent (the centre cell).

``view="padded"`` (registered as ``Maze-11x11-padded``) shows the same channels on a
``(2H - 1) x (2W - 1)`` canvas centred on the agent, cells beyond the map drawn as wall, so the
rooms never wrap around the view's edge (:func:`padded_view`). The dynamics are the same. With the
shield's CNN at conv strides (2, 2) (the same conv cost as (1, 2) on the 11x11 torus view) it
learned level-1 tasks more slowly than the default torus view at (1, 2): mean in-loop success
0.48 against 0.63-0.65 (three torus seeds) at 300k-400k env steps
(``experiments/results/maze_view_probe``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from tljax.envs.cells import EMPTY, FIRST_LETTER, NUM_DOORS, WALL, door_code, key_code
from tljax.envs.grid import (
    absolute,
    argsort_small,
    centre_plane,
    draw_from_pool,
    egocentric,
    flood_fill,
    one_hot_planes,
    select_by_action,
    shift_view,
)
from tljax.envs.rendering import ascii_maze_cells, render_maze_cells
from tljax.envs.types import MOVES, NO_LETTER, Environment, move_offsets

__all__ = ["EMPTY", "FIRST_LETTER", "NUM_DOORS", "WALL", "door_code", "key_code"]  # re-exported

NUM_ROOMS = 4
VIEWS = ("torus", "padded")
# Rooms joined by corridor c: CORRIDOR_ROOMS[c] = (room a, room b).
CORRIDOR_ROOMS = ((0, 1), (2, 3), (0, 2), (1, 3))


class MazeLayout(struct.PyTreeNode):
    """A Maze-world layout.

    Attributes:
        grid: int8[H, W] cell codes: 0 empty, 1 wall, ``2 + i`` letter i, then keys, then doors
            (see :func:`key_code`, :func:`door_code`).
        agent_start: int32[2], ``(row, col)``.
    """

    grid: jax.Array
    agent_start: jax.Array


class MazeState(struct.PyTreeNode):
    """State of one Maze-world episode.

    The map is kept in the agent's frame, rolled (toroidally) so that the agent is on the centre
    cell; the observation is then a one-hot of ``grid`` and a move a static roll.
    :func:`absolute_grid` gives the map in absolute ``(row, col)``.

    Attributes:
        grid: int8[H, W] agent-frame cell codes (picked keys and opened doors become empty).
        position: int32[2], the agent's absolute ``(row, col)``.
        held_keys: bool[2].
        time: int32[], steps taken this episode.
    """

    grid: jax.Array
    position: jax.Array
    held_keys: jax.Array
    time: jax.Array


class MazeParams(struct.PyTreeNode):
    """Traceable parameters of the Maze world.

    Attributes:
        max_steps: int32[], time limit (a truncation).
        target_letter: int32[], the letter whose entering gives reward 1 (-1: no env reward).
        terminate_on_target: bool[], end the episode (terminated) on entering the target letter.
        layout_pool: optional :class:`MazeState` batch with a leading axis ``[pool_size]``: the
            initial states of pre-sampled layouts, which ``reset`` then draws from (see
            :meth:`MazeEnv.make_layout_pool`).
    """

    max_steps: jax.Array
    target_letter: jax.Array
    terminate_on_target: jax.Array
    layout_pool: MazeState | None = None


class MazeEnv(Environment[MazeParams, MazeState]):
    """The four-room Maze world; the object holds only static sizes.

    Args:
        room_size: interior side of each room (4 gives ``Maze-11x11``).
        num_letters: letters spread over the rooms (6 in the paper).
        view: ``"torus"`` (the map rolled around the agent, ``H x W``) or ``"padded"`` (the map
            on a ``(2H - 1) x (2W - 1)`` wall canvas around the agent); see the module docstring.

    Raises:
        ValueError: naming the size that does not fit.
    """

    def __init__(self, room_size: int = 4, num_letters: int = 6, view: str = "torus"):
        if view not in VIEWS:
            raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
        if room_size < 2:
            raise ValueError(f"room_size must be >= 2, got {room_size}")
        if num_letters < NUM_ROOMS:
            raise ValueError(
                f"num_letters must be >= {NUM_ROOMS} (one per room), got {num_letters}"
            )
        if num_letters + NUM_DOORS + 1 > room_size * room_size:
            raise ValueError(
                f"num_letters={num_letters} plus keys and agent may not fit in a room of side "
                f"room_size={room_size}"
            )
        self.room_size = room_size
        self.num_letters = num_letters
        self.height = self.width = 2 * room_size + 3
        self.view = view
        self.name = f"Maze-{self.height}x{self.width}" + ("-padded" if view == "padded" else "")

    def default_params(self) -> MazeParams:
        return MazeParams(
            max_steps=jnp.int32(200),
            target_letter=jnp.int32(self.num_letters - 1),
            terminate_on_target=jnp.bool_(True),
        )

    def observation_shape(self, params: MazeParams | None = None) -> tuple[int, int, int]:
        if self.view == "padded":
            return (2 * self.height - 1, 2 * self.width - 1, self.num_letters + 8)
        return (self.height, self.width, self.num_letters + 8)

    # ----------------------------------------------------------------------------------- layout
    def walls(self) -> jax.Array:
        """bool[H, W]: the outer wall and the middle cross (no corridors)."""
        size, middle = self.height, self.room_size + 1
        index = jnp.arange(size)
        line = (index == 0) | (index == size - 1) | (index == middle)
        return line[:, None] | line[None, :]

    def corridor_cells(self, offsets: jax.Array) -> jax.Array:
        """int32[4, 2]: ``(row, col)`` of each corridor's gap, offsets in ``0..room_size-1``."""
        middle = self.room_size + 1
        upper = 1 + offsets  # in the first half
        lower = middle + 1 + offsets  # in the second half
        return jnp.stack(
            [
                jnp.stack([upper[0], jnp.int32(middle)]),
                jnp.stack([lower[1], jnp.int32(middle)]),
                jnp.stack([jnp.int32(middle), upper[2]]),
                jnp.stack([jnp.int32(middle), lower[3]]),
            ]
        ).astype(jnp.int32)

    def sample_layout(self, key: jax.Array) -> MazeLayout:
        """A solvable layout, drawn by construction (no rejection).

        Args:
            key: a PRNG key.

        Returns:
            A :class:`MazeLayout` (``grid`` int8[H, W], ``agent_start`` int32[2]).
        """
        rs, n_letters = self.room_size, self.num_letters
        # All randomness comes from one uniform draw, sliced: each separate jax.random call adds
        # about 0.3 s of XLA compile time on CPU.
        sizes = {
            "offsets": 4,
            "locked": 4,
            "agent_room": 1,
            "first": 1,
            "near_room": NUM_ROOMS,
            "any_room": 1,
            "extra": n_letters - NUM_ROOMS,
            "letter_order": n_letters,
            "cells": NUM_ROOMS * rs * rs,
        }
        flat = jax.random.uniform(key, (sum(sizes.values()),))
        u, start = {}, 0
        for name, size in sizes.items():
            u[name] = flat[start : start + size]
            start += size

        def uniform_int(values: jax.Array, high: int) -> jax.Array:
            return jnp.minimum((values * high).astype(jnp.int32), high - 1)

        offsets = uniform_int(u["offsets"], rs)
        corridors = self.corridor_cells(offsets)
        locked = argsort_small(u["locked"])[:NUM_DOORS]  # corridors of door 0 and door 1
        is_locked = jnp.zeros((4,), jnp.bool_).at[locked].set(True)

        agent_room = uniform_int(u["agent_room"][0], NUM_ROOMS)
        # Rooms reachable from the agent's room with both doors closed (closure on 4 rooms).
        pairs = jnp.asarray(CORRIDOR_ROOMS, jnp.int32)
        adjacency = jnp.zeros((NUM_ROOMS, NUM_ROOMS), jnp.bool_)
        adjacency = adjacency.at[pairs[:, 0], pairs[:, 1]].set(~is_locked)
        adjacency = adjacency.at[pairs[:, 1], pairs[:, 0]].set(~is_locked)
        reach = jnp.arange(NUM_ROOMS) == agent_room
        for _ in range(NUM_ROOMS - 1):
            reach = reach | jnp.any(adjacency & reach[:, None], axis=0)
        # Key `first` in a random initially reachable room, the other key in any room.
        first = uniform_int(u["first"][0], NUM_DOORS)
        near_room = jnp.argmax(jnp.where(reach, u["near_room"], -1.0)).astype(jnp.int32)
        any_room = uniform_int(u["any_room"][0], NUM_ROOMS)
        key_rooms = jnp.where(jnp.arange(NUM_DOORS) == first, near_room, any_room)
        # Letters: one per room, the rest in random rooms, shuffled among letters.
        extra = uniform_int(u["extra"], NUM_ROOMS)
        letter_rooms = jnp.concatenate([jnp.arange(NUM_ROOMS, dtype=jnp.int32), extra])[
            argsort_small(u["letter_order"])
        ]
        # Items in order: letters, keys, agent. Each takes the next free slot of its room, slots
        # being a random order of the room's cells.
        item_rooms = jnp.concatenate([letter_rooms, key_rooms, agent_room[None]])
        item_codes = jnp.concatenate(
            [
                FIRST_LETTER + jnp.arange(n_letters, dtype=jnp.int32),
                key_code(n_letters, jnp.arange(NUM_DOORS, dtype=jnp.int32)),
                jnp.asarray([EMPTY], jnp.int32),
            ]
        )
        member = jax.nn.one_hot(item_rooms, NUM_ROOMS, dtype=jnp.int32)  # [items, rooms]
        slots = jnp.sum((jnp.cumsum(member, axis=0) - member) * member, axis=1)
        cell_orders = argsort_small(u["cells"].reshape(NUM_ROOMS, rs * rs))
        local = cell_orders[item_rooms, slots]
        rows = 1 + local // rs + (item_rooms // 2) * (rs + 1)
        cols = 1 + local % rs + (item_rooms % 2) * (rs + 1)

        grid = jnp.where(self.walls(), jnp.int8(WALL), jnp.int8(EMPTY))
        corridor_codes = jnp.full((4,), EMPTY, jnp.int32)
        corridor_codes = corridor_codes.at[locked].set(
            door_code(n_letters, jnp.arange(NUM_DOORS, dtype=jnp.int32))
        )
        grid = grid.at[corridors[:, 0], corridors[:, 1]].set(corridor_codes.astype(jnp.int8))
        grid = grid.at[rows[:-1], cols[:-1]].set(item_codes[:-1].astype(jnp.int8))
        start = jnp.stack([rows[-1], cols[-1]]).astype(jnp.int32)
        return MazeLayout(grid=grid, agent_start=start)

    def make_layout_pool(self, key: jax.Array, params: MazeParams, size: int) -> MazeParams:
        """``params`` with the initial states of ``size`` pre-sampled layouts, drawn by ``reset``.

        Args:
            key: a PRNG key.
            params: parameters to extend.
            size: number of layouts (a power of two keeps the draw exactly uniform).

        Raises:
            ValueError: ``size`` < 1.
        """
        if size < 1:
            raise ValueError(f"pool size must be >= 1, got {size}")
        draw = jax.jit(jax.vmap(lambda k: self.state_from_layout(self.sample_layout(k))))
        return params.replace(layout_pool=draw(jax.random.split(key, size)))

    def state_from_layout(self, layout: MazeLayout) -> MazeState:
        """The initial state of ``layout`` (absolute layout -> agent-frame state)."""
        start = layout.agent_start.astype(jnp.int32)
        return MazeState(
            grid=egocentric(layout.grid.astype(jnp.int8), start),
            position=start,
            held_keys=jnp.zeros((NUM_DOORS,), jnp.bool_),
            time=jnp.int32(0),
        )

    # ------------------------------------------------------------------------------ env methods
    def reset_state(self, key: jax.Array, params: MazeParams) -> MazeState:
        if params.layout_pool is None:
            return self.state_from_layout(self.sample_layout(key))
        return draw_from_pool(key, params.layout_pool)

    def step_state(self, key, state: MazeState, action, params: MazeParams):
        """One move; a traced action outside ``0..3`` acts as ``right``."""
        del key  # the dynamics are deterministic
        n_letters, size = self.num_letters, self.height
        centre = size // 2
        # The cell each action moves into: static lookups around the centre of the view.
        code = select_by_action(
            jnp.stack([state.grid[centre + dr, centre + dc] for dr, dc in MOVES]), action
        ).astype(jnp.int32)
        first_key, first_door = key_code(n_letters, 0), door_code(n_letters, 0)
        is_key = (code >= first_key) & (code < first_door)
        is_door = code >= first_door
        # where-chains rather than gathers or scatters: under vmap they fuse into elementwise loops
        # (a scatter at the target cell made the step ~10x slower).
        can_open = is_door & jnp.where(code == first_door, state.held_keys[0], state.held_keys[1])
        moved = (code != WALL) & (~is_door | can_open)
        clears = moved & (is_key | can_open)
        grid = jnp.where(moved, shift_view(state.grid, action), state.grid)
        # After a move the entered cell is the centre of the view: empty it if it was a key or a
        # door being opened.
        grid = jnp.where(jnp.asarray(_centre_mask(size)) & clears, jnp.int8(EMPTY), grid)
        held_keys = state.held_keys | (
            (is_key & moved) & (jnp.arange(NUM_DOORS) == code - first_key)
        )
        offset = select_by_action(move_offsets(), action)
        position = jnp.where(moved, state.position + offset, state.position)
        is_letter = (code >= FIRST_LETTER) & (code < first_key)
        letter = jnp.where(moved & is_letter, code - FIRST_LETTER, NO_LETTER).astype(jnp.int32)
        hit = (letter == params.target_letter) & (letter >= 0)
        reward = hit.astype(jnp.float32)
        time = state.time + 1
        terminated = hit & params.terminate_on_target
        truncated = (time >= params.max_steps) & ~terminated
        state = MazeState(grid=grid, position=position, held_keys=held_keys, time=time)
        return state, reward, terminated, truncated, {"letter": letter}

    def get_obs(self, state: MazeState, params: MazeParams) -> jax.Array:
        grid, height, width = state.grid, self.height, self.width
        if self.view == "padded":
            grid = padded_view(grid, state.position)
            height, width = grid.shape
        planes = one_hot_planes(grid, WALL, self.num_letters + 5)
        held = jnp.broadcast_to(state.held_keys.astype(jnp.uint8), (height, width, NUM_DOORS))
        return jnp.concatenate([planes, held, centre_plane(height, width)], axis=-1)

    def action_mask(self, obs: jax.Array, params: MazeParams) -> jax.Array:
        """``bool[..., 4]``: the move is not into a wall or a door whose key is not held.

        Exact for both views: the observation shows the four cells around the agent (the centre
        cell) and the held keys. Every Maze state has at least one such move.
        """
        del params
        obs = obs.astype(jnp.bool_)
        rows, cols = obs.shape[-3] // 2, obs.shape[-2] // 2  # the agent's cell
        around = jnp.stack([obs[..., rows + dr, cols + dc, :] for dr, dc in MOVES], axis=-2)
        # get_obs's channels: code WALL + k on plane k (wall first, door 1 last), then held keys.
        door = door_code(self.num_letters, 0) - WALL
        held = obs[..., None, rows, cols, door + NUM_DOORS : door + 2 * NUM_DOORS]  # [..., 1, 2]
        locked = (around[..., door : door + NUM_DOORS] & ~held).any(axis=-1)
        return ~(around[..., 0] | locked)

    def render(self, state: MazeState, params: MazeParams) -> jax.Array:
        return render_maze(state, self.num_letters)

    def render_ascii(self, state: MazeState, params: MazeParams) -> str:
        return ascii_maze(state, self.num_letters)


def padded_view(grid: jax.Array, position: jax.Array) -> jax.Array:
    """The agent-frame map on a ``(2H - 1) x (2W - 1)`` canvas, cells beyond the map as wall.

    Every offset ``(dr, dc)`` with ``|dr| < H``, ``|dc| < W`` from the agent has its own cell, so
    the rooms stay contiguous around the agent wherever it stands (the torus view wraps them).

    Args:
        grid: int8[H, W] agent-frame cell codes (agent on the centre cell).
        position: int32[2], the agent's absolute ``(row, col)``.

    Returns:
        int8[2H - 1, 2W - 1] cell codes, agent on the centre cell.
    """
    height, width = grid.shape
    d_rows = np.arange(-(height - 1), height)
    d_cols = np.arange(-(width - 1), width)
    tiled = grid[(height // 2 + d_rows) % height][:, (width // 2 + d_cols) % width]
    inside_r = (position[0] + d_rows >= 0) & (position[0] + d_rows < height)
    inside_c = (position[1] + d_cols >= 0) & (position[1] + d_cols < width)
    return jnp.where(inside_r[:, None] & inside_c[None, :], tiled, jnp.int8(WALL))


def _centre_mask(size: int) -> np.ndarray:
    """bool[size, size]: True on the centre cell only."""
    mask = np.zeros((size, size), bool)
    mask[size // 2, size // 2] = True
    return mask


def absolute_grid(state: MazeState) -> jax.Array:
    """int8[H, W]: the state's cell codes in absolute ``(row, col)``."""
    return absolute(state.grid, state.position)


def maze_layout_solvable(layout: MazeLayout, num_letters: int) -> jax.Array:
    """bool[]: from the start, every letter and key can be reached, opening doors with keys.

    Staged flood fill: flood through empty, letter and key cells; collect the keys reached; open
    the doors whose key is held; repeat (``NUM_DOORS + 1`` stages suffice). A key counts only if
    it is reached before its own door opens, which the staging guarantees.
    """
    grid = layout.grid.astype(jnp.int32)
    first_key, first_door = key_code(num_letters, 0), door_code(num_letters, 0)
    start = (
        jnp.zeros(grid.shape, jnp.bool_)
        .at[layout.agent_start[0], layout.agent_start[1]]
        .set(True)
    )
    held = jnp.zeros((NUM_DOORS,), jnp.bool_)
    reached = start
    for _ in range(NUM_DOORS + 1):
        open_doors = (grid >= first_door) & held[jnp.clip(grid - first_door, 0, NUM_DOORS - 1)]
        passable = ((grid != WALL) & (grid < first_door)) | open_doors
        reached = flood_fill(start, passable)
        keys_reached = jnp.stack(
            [jnp.any(reached & (grid == first_key + k)) for k in range(NUM_DOORS)]
        )
        held = held | keys_reached
    items = (grid >= FIRST_LETTER) & (grid < first_door)
    start_ok = grid[layout.agent_start[0], layout.agent_start[1]] == EMPTY
    return jnp.all(~items | reached) & start_ok


def render_maze(state: MazeState, num_letters: int) -> jax.Array:
    """uint8[H * CELL, W * CELL, 3]: a top-down picture of one Maze state (jittable; see
    :mod:`tljax.envs.rendering`)."""
    return render_maze_cells(absolute_grid(state), state.position, num_letters)


def ascii_maze(state: MazeState, num_letters: int) -> str:
    """Text picture of one (unbatched) Maze state, one line per row, then a status line."""
    return ascii_maze_cells(absolute_grid(state), state.position, state.held_keys, state.time,
                            num_letters)  # fmt: skip
