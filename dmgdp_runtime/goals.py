"""Goal-reaching tasks (gymnasium-robotics PointMaze and AntMaze): their dict observations flattened
in one documented order, and the waypoint controller that records datasets the way D4RL's maze2d
and Minari's pointmaze datasets were recorded. Torch-free.

Flattened order: `observation`, then for AntMaze `achieved_goal` (in v5 the ant's own x, y is only
there, where D4RL's antmaze observations had it), then `desired_goal`. The model's metadata names
the parts and their sizes (`dmgdp.observation_parts`), so the runtime, the node and the bridge
assemble the same vector.
"""

from __future__ import annotations

from collections import deque

import numpy as np

OBSERVATION, ACHIEVED_GOAL, DESIRED_GOAL = "observation", "achieved_goal", "desired_goal"


def register_envs() -> None:
    """Make the gymnasium-robotics ids (PointMaze_UMaze-v3, AntMaze_UMaze-v5, ...) known to gym.make."""
    try:
        import gymnasium as gym
        import gymnasium_robotics
    except ImportError:  # the [sim] extra without the maze environments: MuJoCo locomotion only
        return
    gym.register_envs(gymnasium_robotics)


def is_goal_env(env_id: str | None) -> bool:
    return bool(env_id) and ("PointMaze" in env_id or "AntMaze" in env_id)


def observation_parts(env_id: str, sizes: dict[str, int]) -> list[tuple[str, int]]:
    """[(part, size), ...] in the flattened order for this environment's dict observation."""
    names = [OBSERVATION, ACHIEVED_GOAL, DESIRED_GOAL] if "AntMaze" in env_id else [OBSERVATION, DESIRED_GOAL]
    missing = [n for n in names if n not in sizes]
    if missing:
        raise ValueError(f"{env_id}: the observation has no {missing} (it has {sorted(sizes)})")
    return [(name, int(sizes[name])) for name in names]


def space_sizes(space) -> dict[str, int]:
    """{part: size} of a gymnasium Dict observation space."""
    return {name: int(np.prod(sub.shape)) for name, sub in space.spaces.items()}


def flatten(observation: dict, parts: list[tuple[str, int]]) -> np.ndarray:
    """One observation (each part [size]) or a sequence of them (each part [T, size]) as one array."""
    arrays = [np.asarray(observation[name], dtype=np.float64) for name, _ in parts]
    for (name, size), arr in zip(parts, arrays):
        if arr.shape[-1:] != (size,):
            raise ValueError(f"observation part {name} has shape {arr.shape}, expected [..., {size}]")
    return np.concatenate(arrays, axis=-1)


class WaypointController:
    """PointMaze's expert, as in D4RL maze2d: a breadth-first plan over the maze grid to the goal's
    cell gives the next cell's centre as the waypoint (the goal itself in the goal's cell), and a PD
    controller drives the point there; Gaussian action noise makes the data imperfect."""

    def __init__(self, env, noise_std: float = 0.5, p_gain: float = 10.0, d_gain: float = -1.0,
                 seed: int = 0):
        self.maze = env.unwrapped.maze
        self.grid = np.asarray(self.maze.maze_map)
        self.noise_std, self.p_gain, self.d_gain = noise_std, p_gain, d_gain
        self.rng = np.random.default_rng(seed)
        self._goal_cell = None
        self._distance: dict[tuple[int, int], int] = {}

    def _plan(self, goal_cell: tuple[int, int]) -> None:
        """Distances (in cells) from every free cell to the goal's cell."""
        self._goal_cell, self._distance = goal_cell, {goal_cell: 0}
        queue = deque([goal_cell])
        while queue:
            r, c = queue.popleft()
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                cell = (r + dr, c + dc)
                if (0 <= cell[0] < self.grid.shape[0] and 0 <= cell[1] < self.grid.shape[1]
                        and self.grid[cell] != 1 and cell not in self._distance):
                    self._distance[cell] = self._distance[(r, c)] + 1
                    queue.append(cell)

    def waypoint(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        goal_cell = tuple(int(v) for v in self.maze.cell_xy_to_rowcol(goal))
        if goal_cell != self._goal_cell:
            self._plan(goal_cell)
        cell = tuple(int(v) for v in self.maze.cell_xy_to_rowcol(position))
        if cell == goal_cell or cell not in self._distance:
            return np.asarray(goal, dtype=np.float64)
        r, c = cell
        neighbours = [(r + dr, c + dc) for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        best = min((n for n in neighbours if n in self._distance), key=self._distance.get)
        return np.asarray(self.maze.cell_rowcol_to_xy(np.asarray(best)), dtype=np.float64)

    def __call__(self, observation: dict) -> np.ndarray:
        state = np.asarray(observation[OBSERVATION], dtype=np.float64)
        position, velocity = state[:2], state[2:4]
        target = self.waypoint(position, np.asarray(observation[DESIRED_GOAL], dtype=np.float64))
        action = self.p_gain * (target - position) + self.d_gain * velocity
        action = action + self.noise_std * self.rng.standard_normal(action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)
