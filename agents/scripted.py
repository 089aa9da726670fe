"""A scripted oracle that reads the true target position: the reference every learned policy faces."""

from __future__ import annotations

from typing import Any

import numpy as np

# Action ids of KukaPick-v0 (see kukapick.envs.kuka_pick_env.ACTION_NAMES).
_LEFT, _RIGHT, _DOWN, _FORWARD, _BACKWARD = 1, 2, 3, 4, 5


def oracle_action(info: dict[str, Any], action_step_m: float = 0.02) -> int:
    """Greedy action from ``info``: close the larger horizontal gap first, then descend.

    A horizontal error within half an action step is left alone, since one more step would overshoot.
    """
    error = np.asarray(info["target_position"]) - np.asarray(info["ee_position"])
    axis = int(np.argmax(np.abs(error[:2])))
    if abs(error[axis]) <= action_step_m / 2:
        return _DOWN
    if axis == 0:
        return _FORWARD if error[0] > 0 else _BACKWARD
    return _LEFT if error[1] > 0 else _RIGHT
