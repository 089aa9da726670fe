"""SA-Net's labels: the arm's state (grid cell and heading) and action, as in the thesis (section 1.5.2).

State ``X`` 0-4, ``Y`` 0-8, ``Z`` 0-6: the tool centre point's cell in a 5 x 9 x 7 grid over the arm's
workspace (:data:`GRID`). ``theta`` 0-5: the axis the gripper points along, nearest of North (+x, away
from the robot's base), South (-x), East (-y), West (+y), Up (+z) and Down (-z). Action 0-6: the
environment's seven actions (:data:`kukapick.envs.kuka_pick_env.ACTION_NAMES`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kukapick.envs.kuka_pick_env import ACTION_NAMES

HEADING_NAMES = ("north", "south", "east", "west", "up", "down")
#: World unit vector of each heading, in :data:`HEADING_NAMES` order.
HEADING_DIRECTIONS = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, 1], [0, 0, -1]], dtype=float
)
HEAD_NAMES = ("x", "y", "z", "theta", "action")


@dataclass(frozen=True)
class WorkspaceGrid:
    """A box over the tray cut into ``cells`` along x, y, z (world metres)."""

    low_m: tuple[float, float, float] = (0.15, -0.40, -0.125)
    high_m: tuple[float, float, float] = (0.80, 0.41, 0.505)
    cells: tuple[int, int, int] = (5, 9, 7)

    @property
    def cell_size_m(self) -> np.ndarray:
        return (np.array(self.high_m) - np.array(self.low_m)) / np.array(self.cells)

    def contains(self, point_m: np.ndarray) -> bool:
        point = np.asarray(point_m, dtype=float)
        return bool(np.all(point >= self.low_m) and np.all(point <= self.high_m))

    def cell(self, point_m: np.ndarray) -> tuple[int, int, int]:
        """Grid cell (X, Y, Z) of a world point; points outside the box go to the nearest edge cell."""
        index = np.floor((np.asarray(point_m, dtype=float) - self.low_m) / self.cell_size_m).astype(int)
        x, y, z = np.clip(index, 0, np.array(self.cells) - 1)
        return int(x), int(y), int(z)

    def distance_to_face_m(self, points_m: np.ndarray) -> np.ndarray:
        """Per point and axis ``(N, 3)``: how far (m) it lies from the nearest cell face, the grid's outer
        faces included (and, for a point outside the grid, from the face of the cell it would fall in if
        the grid went on)."""
        offset = (np.asarray(points_m, dtype=float) - self.low_m) % self.cell_size_m
        return np.minimum(offset, self.cell_size_m - offset)

    def cell_centre_m(self, cell: tuple[int, int, int]) -> np.ndarray:
        return np.array(self.low_m) + (np.asarray(cell) + 0.5) * self.cell_size_m


#: The thesis's 5 x 9 x 7 grid over the arm's workspace above the table: cells of 13 cm in x, 9 cm in
#: y and z; its floor is 5 cm above the tray floor (z = -0.175 m), the pick task's grasp height. It
#: reaches back to x = 0.15 m because only there can the gripper point South (back at the base), and
#: up to 0.68 m above the tray, where it can point Up.
GRID = WorkspaceGrid()
NUM_CLASSES = {"x": GRID.cells[0], "y": GRID.cells[1], "z": GRID.cells[2],
               "theta": len(HEADING_NAMES), "action": len(ACTION_NAMES)}


def heading_label(approach_axis: np.ndarray) -> int:
    """Heading class (index into :data:`HEADING_NAMES`) nearest to a gripper approach axis."""
    axis = np.asarray(approach_axis, dtype=float)
    norm = np.linalg.norm(axis)
    if not np.isfinite(norm) or norm == 0:
        raise ValueError(f"approach axis must be a non-zero finite vector, got {approach_axis!r}")
    return int(np.argmax(HEADING_DIRECTIONS @ (axis / norm)))


def accuracy_by_head(predicted: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Per head of :data:`HEAD_NAMES`, the share (0-1) of the rows of ``predicted`` and ``truth`` labels
    ``(N, 5)`` that agree."""
    return {name: float(np.mean(predicted[:, i] == truth[:, i])) for i, name in enumerate(HEAD_NAMES)}
