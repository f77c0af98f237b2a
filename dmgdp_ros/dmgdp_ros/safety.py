"""What the policy node may send to the actuators (numpy only, no ROS state): the safe action for
each kind of command interface, per-joint command limits, and a slew (rate) limit."""

from __future__ import annotations

import numpy as np

# zero: velocity or effort interfaces (a zero command stops the joint);
# hold_measured: position interfaces (the joints' measured positions, from the JointState input);
# hold_last: the last action sent (for an interface where repeating it is what stands still).


class CommandLimits:
    """Every action the node publishes passes through here.

    Limits: [low, high] per action dimension, the intersection of the model's action bounds and the
    `action_min` / `action_max` parameters (empty: the model's bounds). Slew: at most `max_rate`
    action units per second of change between two policy actions (0: no limit). Safe actions are
    limited but never slewed: a stop must not be delayed."""

    def __init__(self, model_low, model_high, action_min=(), action_max=(), max_rate: float = 0.0):
        model_low, model_high = np.asarray(model_low, np.float64), np.asarray(model_high, np.float64)
        self.low, self.high = model_low.copy(), model_high.copy()
        for name, values, combine in (("action_min", action_min, np.maximum), ("action_max", action_max, np.minimum)):
            if len(values) == 0:
                continue
            if len(values) != model_low.size or not np.isfinite(values).all():
                raise ValueError(f"parameter {name} needs {model_low.size} finite values (one per action), got {list(values)}")
            target = self.low if name == "action_min" else self.high
            target[:] = combine(target, np.asarray(values, np.float64))
        if (self.low > self.high).any():
            raise ValueError(f"action_min / action_max leave no room inside the model's bounds: "
                             f"low {self.low.tolist()} > high {self.high.tolist()}")
        if not np.isfinite(max_rate) or max_rate < 0:
            raise ValueError(f"parameter max_action_rate must be finite and >= 0, got {max_rate!r}")
        self.max_rate = float(max_rate)

    def clip(self, action: np.ndarray) -> np.ndarray:
        return np.clip(action, self.low, self.high)

    def shape(self, action: np.ndarray, previous: np.ndarray | None, dt_s: float | None) -> np.ndarray:
        """A policy action, limited, and slewed from `previous` over `dt_s` seconds."""
        action = self.clip(action)
        if self.max_rate > 0 and previous is not None and dt_s is not None:
            step = self.max_rate * dt_s
            action = np.clip(action, previous - step, previous + step)
        return action


def safe_action(kind: str, limits: CommandLimits, last_action: np.ndarray | None,
                measured_positions: np.ndarray | None) -> np.ndarray:
    """The safe action of `kind` (node_params.SAFE_ACTIONS), inside the limits. Without what it needs (no action sent
    yet, no joint positions seen yet) a hold falls back to zero."""
    if kind == "hold_last" and last_action is not None:
        return limits.clip(last_action)
    if kind == "hold_measured" and measured_positions is not None:
        return limits.clip(measured_positions)
    return limits.clip(np.zeros_like(limits.low))
