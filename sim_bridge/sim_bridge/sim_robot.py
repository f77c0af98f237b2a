"""One simulated robot of the bridge: its Gymnasium environment, topics, episode and counters."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger

from dmgdp_runtime import transition_msg
from dmgdp_runtime.dds import WARN_EVERY_S, keep_last_qos, spin_until, wait_for_peer
from dmgdp_runtime import envs
from dmgdp_runtime.goals import DESIRED_GOAL, flatten, observation_parts, space_sizes
from dmgdp_runtime.scores import normalized_score

TRANSITION_DEPTH = 1000  # reliable, kept for a recorder that reads slower than the simulation for a while


def control_period(env) -> float:
    """Seconds per env step: MuJoCo envs' dt, a maze's inner robot's (PointMaze, AntMaze), or
    OGBench's control timestep."""
    inner = env.unwrapped
    for name in ("point_env", "ant_env"):
        inner = getattr(inner, name, inner)
    if not hasattr(inner, "dt") and hasattr(inner, "control_timestep"):  # OGBench's manipulation envs
        return float(inner.control_timestep())
    return float(inner.dt)


def make_env(env_id: str, max_episode_steps: int, record_path: str, size: list[int]):
    render = {"render_mode": "rgb_array", "width": size[0], "height": size[1]} if record_path else {}
    return envs.make_env(env_id, max_episode_steps or None, **render)


class EpisodeFailed(Exception):
    """The policy did not answer in time: the episode ends here and is recorded as failed."""


@dataclass
class Episode:
    """A robot's episode in progress."""
    index: int
    seed: int
    obs: Any
    action: np.ndarray  # realtime: applied until the first answer arrives
    rejected_before: int
    started: float = 0.0  # set once the policy has confirmed the new episode
    total: float = 0.0
    steps: int = 0
    missed: int = 0
    terminated: bool = False
    truncated: bool = False
    success: bool = False
    reports_success: bool = False  # the env reports info["success"] (mazes, OGBench)
    failure: str | None = None
    frames: list | None = None
    sent: float = 0.0  # when its latest observation was published

    @property
    def over(self) -> bool:
        return self.failure is not None or self.terminated or self.truncated


class SimRobot:
    """One simulated robot of the bridge: its environment, its topics (under `name`, if any), and its
    episodes, advanced one step at a time by the node's loop (which steps every robot side by side)."""

    def __init__(self, node: Node, name: str, seed: int, record_path: str):
        p = node.p
        self.node, self.name, self.seed, self.p, self.record_path = node, name, seed, p, record_path
        self.env = make_env(p["env_id"], p["max_episode_steps"], record_path, list(p["record_size"]))
        self.act_dim = int(np.prod(self.env.action_space.shape))
        # a goal-reaching env's dict observation: flattened (goals.py), its desired goal apart with goal_topic
        space = self.env.observation_space
        self.parts = observation_parts(p["env_id"], space_sizes(space)) if hasattr(space, "spaces") else None
        self.parts_without_goal = [part for part in self.parts or [] if part[0] != DESIRED_GOAL]

        def topic(base: str) -> str:
            return f"{name}/{base}" if name else base

        qos = keep_last_qos(p["qos_reliability"], p["qos_depth"])
        self.obs_pub = node.create_publisher(Float64MultiArray, topic(p["observation_topic"]), qos)
        self.action_sub = node.create_subscription(Float64MultiArray, topic(p["action_topic"]), self._on_action, qos)
        self.goal_pub = (node.create_publisher(Float64MultiArray, topic(p["goal_topic"]), qos)
                         if p["goal_topic"] and self.parts else None)
        self.transition_pub = (node.create_publisher(Float64MultiArray, topic(p["transition_topic"]),
                                                     keep_last_qos("reliable", TRANSITION_DEPTH))
                               if p["transition_topic"] else None)
        service = p["policy_reset_service"].replace("{robot}", name)
        self.reset_client = node.create_client(Trigger, service) if service else None
        self._reset_confirmed = False

        self._fresh: np.ndarray | None = None  # the valid action received since the last observation
        self._fresh_at = 0.0
        self.rejected = 0
        self.rtts_us: list[float] = []
        self.ep: Episode | None = None
        self.episodes: list[dict] = []  # the summaries of its finished episodes
        self.failure: str | None = None  # what ended its run early

    def describe(self, text: str) -> str:
        return f"{self.name}: {text}" if self.name else text

    # ------------------------------------------------------------------ topics
    def _on_action(self, msg: Float64MultiArray) -> None:
        action = np.asarray(msg.data, dtype=np.float64)
        if action.shape != (self.act_dim,) or not np.isfinite(action).all():
            self.rejected += 1
            self.node.get_logger().warning(self.describe(
                f"action rejected ({self.rejected} so far): need {self.act_dim} finite values, got "
                f"{action.tolist()[:8]}"), throttle_duration_sec=WARN_EVERY_S)
            return
        self._fresh, self._fresh_at = action, time.perf_counter()

    @property
    def answered(self) -> bool:
        return self._fresh is not None

    def _flat(self, obs) -> np.ndarray:
        return flatten(obs, self.parts) if self.parts else np.asarray(obs, dtype=np.float64)

    def publish_observation(self) -> None:
        self._fresh = None  # anything older (a late answer, a watchdog's safe action) is not this step's
        obs = self.ep.obs
        if self.goal_pub is not None:  # the goal first: the policy needs it to act on the observation
            self.goal_pub.publish(Float64MultiArray(data=np.asarray(obs[DESIRED_GOAL], np.float64).ravel().tolist()))
            values = flatten(obs, self.parts_without_goal)
        else:
            values = self._flat(obs)
        self.ep.sent = time.perf_counter()
        self.obs_pub.publish(Float64MultiArray(data=values.tolist()))

    def _take_fresh(self) -> np.ndarray | None:
        action, self._fresh = self._fresh, None
        if action is not None:
            self.rtts_us.append((self._fresh_at - self.ep.sent) * 1e6)
        return action

    def wait_for_policy(self) -> None:
        timeout = self.p["discovery_timeout_s"]
        if not wait_for_peer(self.node, self.obs_pub, self.action_sub, timeout):
            raise EpisodeFailed(f"no policy on {self.obs_pub.topic_name} -> {self.action_sub.topic_name} "
                                f"after {timeout} s")
        # A recording must not miss the first steps: the recorder's transition subscription, and this
        # side's match of its observation and /clock subscriptions too (a writer sends only to the readers
        # it has matched, and discovery runs on each side on its own).
        clock = self.node.clock_pub
        if self.transition_pub is not None and not spin_until(self.node, lambda: (
                self.transition_pub.get_subscription_count() > 0 and self.obs_pub.get_subscription_count() > 1
                and (clock is None or clock.get_subscription_count() > 0)), timeout):
            raise EpisodeFailed(f"no recorder on {self.transition_pub.topic_name} and {self.obs_pub.topic_name} "
                                f"after {timeout} s")

    def _publish_transition(self, obs, action, reward, terminated, truncated, next_obs):
        """For a recording (transition_topic): the step with its observations flattened."""
        if self.transition_pub is not None:
            self.transition_pub.publish(transition_msg.encode(Float64MultiArray, MultiArrayDimension, transition_msg.Transition(
                self.ep.index, self.ep.steps, float(reward), bool(terminated), bool(truncated), self._flat(obs),
                action, self._flat(next_obs))))

    # ------------------------------------------------------------------ episodes
    def reset_policy(self) -> None:
        """Tell the policy that a new episode starts (its OOD pair and last action are forgotten). The
        first call waits up to discovery_timeout_s for the service, later ones action_timeout_s."""
        if self.reset_client is None:
            return
        name = self.reset_client.srv_name
        wait = self.p["action_timeout_s"] if self._reset_confirmed else self.p["discovery_timeout_s"]
        if not self.reset_client.wait_for_service(timeout_sec=wait):
            raise EpisodeFailed(f"no answer from the policy: no service {name} within {wait} s")
        future = self.reset_client.call_async(Trigger.Request())
        rclpy.spin_until_future_complete(self.node, future, timeout_sec=self.p["action_timeout_s"])
        if not (future.done() and future.result().success):
            raise EpisodeFailed(f"no answer from the policy: {name} did not confirm the new episode "
                                f"within {self.p['action_timeout_s']} s")
        self._reset_confirmed = True

    def start_episode(self) -> None:
        index = len(self.episodes)
        obs, _ = envs.reset(self.env, self.seed + index)
        self.ep = Episode(index, self.seed + index, obs, np.zeros(self.act_dim), self.rejected)
        try:
            self.reset_policy()
        except EpisodeFailed as exc:  # recorded as a failed episode, like a missing action
            self.ep.failure = str(exc)
        self.ep.started = time.perf_counter()
        if self.record_path and index == 0:
            self.ep.frames = [self.env.render()]

    def step(self, lockstep: bool) -> bool:
        """Apply this step's action: lockstep, the answer to the observation (none fails the episode);
        realtime, the latest answer (none: the previous action again, counted as missed). Whether it stepped."""
        ep = self.ep
        fresh = self._take_fresh()
        if fresh is not None:
            ep.action = fresh
        elif lockstep:
            ep.failure = f"no valid action within {self.p['action_timeout_s']} s at step {ep.steps}"
            return False
        else:
            ep.missed += 1
        next_obs, reward, ep.terminated, ep.truncated, info = self.env.step(ep.action)
        ep.reports_success = ep.reports_success or "success" in info
        ep.success = ep.success or bool(info.get("success", False))
        self._publish_transition(ep.obs, ep.action, reward, ep.terminated, ep.truncated, next_obs)
        ep.obs = next_obs
        ep.total += float(reward)
        ep.steps += 1
        if ep.frames is not None:
            ep.frames.append(self.env.render())
        return True

    def end_episode(self) -> dict:
        ep = self.ep
        if ep.frames is not None:
            self._write_recording(ep.frames)
        summary = {"type": "episode", **self._who(), "episode": ep.index, "seed": ep.seed, "return": ep.total,
                   "length": ep.steps, "normalized_score": normalized_score(ep.total, self.node.ref),
                   "terminated": bool(ep.terminated), "truncated": bool(ep.truncated),
                   "failed": ep.failure is not None, "reason": ep.failure, "missed": ep.missed,
                   **({"success": ep.success} if ep.reports_success else {}),
                   "rejected": self.rejected - ep.rejected_before, "wall_s": time.perf_counter() - ep.started}
        self.episodes.append(summary)
        self.failure = self.failure or ep.failure
        self.ep = None
        return summary

    def run_summary(self) -> dict:
        steps, wall = sum(e["length"] for e in self.episodes), sum(e["wall_s"] for e in self.episodes)
        rtts = np.asarray(self.rtts_us) if self.rtts_us else np.asarray([np.nan])
        return {"type": "run", **self._who(), "env_id": self.p["env_id"], "mode": self.p["mode"],
                "episodes": len(self.episodes), "failed": self.failure is not None, "reason": self.failure,
                "steps": steps, "steps_per_s": steps / wall if wall > 0 else 0.0,
                "rtt_p50_us": float(np.percentile(rtts, 50)), "rtt_p99_us": float(np.percentile(rtts, 99)),
                "rejected": self.rejected, "missed": sum(e["missed"] for e in self.episodes)}

    def _who(self) -> dict:
        return {"robot": self.name} if self.name else {}

    def _write_recording(self, frames: list[np.ndarray]) -> None:
        """Atomically: a half-written video is never left under the requested name."""
        import imageio.v2 as imageio  # only with record_path

        path = self.record_path
        root, ext = os.path.splitext(path)
        tmp = f"{root}.partial{ext}"
        dt = control_period(self.env)
        if ext.lower() == ".gif":
            imageio.mimsave(tmp, frames, duration=1000.0 * dt, loop=0)
        else:
            imageio.mimsave(tmp, frames, fps=1.0 / dt, macro_block_size=8)
        os.replace(tmp, path)
        self.node.get_logger().info(f"recorded episode 0 ({len(frames)} frames at {1.0 / dt:.0f} fps) to {path}")

    def flush_transitions(self) -> None:
        """Before the process (and its writer's history) goes: every transition acknowledged by the
        recorder. Matching is discovered on each side on its own, and a short run can end before the
        recorder's side has matched this writer."""
        if self.transition_pub is None:
            return
        if not self.transition_pub.wait_for_all_acked(Duration(seconds=self.p["discovery_timeout_s"])):
            self.node.get_logger().warning(f"not every transition on {self.transition_pub.topic_name} was "
                                           f"acknowledged within {self.p['discovery_timeout_s']} s: the recording "
                                           "may miss some")
