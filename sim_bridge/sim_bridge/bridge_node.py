"""sim_bridge: a Gymnasium MuJoCo environment standing in for the robot, over ROS 2 topics.

    sim_bridge --ros-args -p env_id:=Hopper-v5 -p mode:=lockstep -p episodes:=10

It publishes each observation (std_msgs/Float64MultiArray) and applies the actions it receives.
  lockstep:  publish observation k, wait for its action, step. Deterministic for a seed; an action
             that does not come within `action_timeout_s` ends the episode as a recorded failure.
  realtime:  step at the environment's control rate with the latest action, count the steps that
             had no fresh action (the previous one is applied again).
Both publish /clock (sim time) so nodes can run with use_sim_time. A wrong-length or non-finite
action is rejected, counted and never applied. Each episode's summary goes to `summary_topic`
(std_msgs/String, JSON) and, if `summary_path` is set, to a JSON-lines file; the last line of that
file is the run's summary. Exit code: 0 when every episode finished, 1 on a failure, 2 when stopped
early by a signal.

With `robots` (a list of names), one process steps one environment per robot, each on its own
topics under its name and seeded seed + i, all in one loop; its summaries carry a "robot" key.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String
from std_srvs.srv import Trigger

from dmgdp_runtime import transition_msg
from dmgdp_runtime.dds import WARN_EVERY_S, exit_guard, keep_last_qos, spin_until, wait_for_peer
from dmgdp_runtime.goals import DESIRED_GOAL, flatten, observation_parts, register_envs, space_sizes
from dmgdp_runtime.scores import normalized_score, reference_scores

MODES = ("lockstep", "realtime")

PARAMETERS = {
    "env_id": ("Hopper-v5", "Gymnasium environment id (any MuJoCo env: Hopper-v5, HalfCheetah-v5, ...)"),
    "mode": ("lockstep", "lockstep (wait for each action) or realtime (the env's control rate)"),
    "episodes": (1, "episodes to run, then exit"),
    "seed": (0, "episode k is reset with seed + k"),
    "max_episode_steps": (0, "time limit; 0 keeps the environment's own"),
    "observation_topic": ("observation", "where observations are published"),
    "action_topic": ("action", "where actions (std_msgs/Float64MultiArray) are read"),
    "summary_topic": ("episode_summary", "per-episode summaries (std_msgs/String, JSON)"),
    "summary_path": ("", "also append the summaries to this JSON-lines file"),
    "action_timeout_s": (5.0, "lockstep: an action later than this fails the episode"),
    "discovery_timeout_s": (30.0, "how long to wait for the policy to appear on the topics"),
    "realtime_rate_hz": (0.0, "realtime: steps per second; 0 takes the env's control rate (1 / dt)"),
    "publish_clock": (True, "publish /clock with the simulation time"),
    "qos_reliability": ("reliable", "reliable or best_effort"),
    "qos_depth": (1, "history depth of the observation and action topics"),
    "ref_scores": ([0.0], "[random, expert] returns for the normalised score; one value: the D4RL table"),
    "record_path": ("", "render episode 0 offscreen into this .mp4 or .gif (MUJOCO_GL=egl or osmesa)"),
    "record_size": ([480, 360], "width and height of the recording"),
    "policy_reset_service": ("", "std_srvs/Trigger called before every episode, e.g. /policy_node/reset "
                                 "(the policy starts a new episode; {robot} stands for the robot's name, as in "
                                 "/policy_node/{robot}/reset); empty: none"),
    "robots": ([], "several robots in this process: one environment per name, its topics under that name "
                   "(NAME/observation_topic, NAME/action_topic, ...), robot i seeded seed + i, all stepped in "
                   "one loop; the recording follows the first. Empty: one robot on the topics as named"),
    "goal_topic": ("", "goal-reaching envs: publish the desired goal (std_msgs/Float64MultiArray) here before each "
                       "observation, which then lacks it; empty: the goal stays in the observation"),
    "transition_topic": ("", "publish every step (observation, action, reward, terminated, truncated, next "
                             "observation: dmgdp_runtime.transition_msg) here, for recording; waits for a "
                             "subscriber before the first episode. Empty: none"),
}
TRANSITION_DEPTH = 1000  # reliable, kept for a recorder that reads slower than the simulation for a while


def _control_period(env) -> float:
    """Seconds per env step: MuJoCo envs' dt, or a maze's inner robot's (PointMaze, AntMaze)."""
    inner = env.unwrapped
    for name in ("point_env", "ant_env"):
        inner = getattr(inner, name, inner)
    return float(inner.dt)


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
    failure: str | None = None
    frames: list | None = None
    sent: float = 0.0  # when its latest observation was published

    @property
    def over(self) -> bool:
        return self.failure is not None or self.terminated or self.truncated


class SimRobot:
    """One simulated robot of the bridge: its environment, its topics (under `name`, if any), and its
    episodes, advanced one step at a time by the node's loop (which steps every robot side by side)."""

    def __init__(self, node: "BridgeNode", name: str, seed: int, record_path: str):
        p = node.p
        self.node, self.name, self.seed, self.p, self.record_path = node, name, seed, p, record_path
        self.env = _make_env(p["env_id"], p["max_episode_steps"], record_path, list(p["record_size"]))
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
        obs, _ = self.env.reset(seed=self.seed + index)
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
                   **({"success": ep.success} if self.parts else {}),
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
        dt = _control_period(self.env)
        if ext.lower() == ".gif":
            imageio.mimsave(tmp, frames, duration=1000.0 * dt, loop=0)
        else:
            imageio.mimsave(tmp, frames, fps=1.0 / dt, macro_block_size=8)
        os.replace(tmp, path)
        self.node.get_logger().info(f"recorded episode 0 ({len(frames)} frames at {1.0 / dt:.0f} fps) to {path}")

    def flush_transitions(self) -> None:
        """Before the process (and its writer's history) goes: every transition acknowledged by the
        recorder. Matching is discovered on each side on its own, and a short run can end before the
        recorder's side has matched this writer (a 28-step run under load lost all its transitions)."""
        if self.transition_pub is None:
            return
        if not self.transition_pub.wait_for_all_acked(Duration(seconds=self.p["discovery_timeout_s"])):
            self.node.get_logger().warning(f"not every transition on {self.transition_pub.topic_name} was "
                                           f"acknowledged within {self.p['discovery_timeout_s']} s: the recording "
                                           "may miss some")


def _make_env(env_id: str, max_episode_steps: int, record_path: str, size: list[int]):
    import gymnasium as gym  # the [sim] extra: loads MuJoCo, after the parameters were checked

    register_envs()
    render = {"render_mode": "rgb_array", "width": size[0], "height": size[1]} if record_path else {}
    return gym.make(env_id, max_episode_steps=max_episode_steps or None, **render)


class BridgeNode(Node):
    """The bridge: one SimRobot, or one per name in `robots` (robot i seeded seed + i), all stepped in
    one loop on this thread: publish every robot's observation, wait (lockstep: for every answer;
    realtime: for the tick), step every robot. With one robot this is the single robot's loop."""

    def __init__(self):
        super().__init__("sim_bridge")
        p = {name: self.declare_parameter(name, Parameter.Type.STRING_ARRAY if default == [] else default,
                                          ParameterDescriptor(description=text, read_only=True)).value
             for name, (default, text) in PARAMETERS.items()}  # an empty list's type must be spelt out
        if p["mode"] not in MODES:
            raise ValueError(f"parameter mode must be one of {list(MODES)}, got {p['mode']!r}")
        names = list(p["robots"] or [])
        if len(set(names)) != len(names) or not all(n and "/" not in n for n in names):
            raise ValueError(f"parameter robots must be distinct, non-empty names without '/', got {names}")
        self.p = p
        ref = list(p["ref_scores"])
        self.ref = tuple(ref) if len(ref) == 2 else reference_scores(p["env_id"])
        self.summary_pub = self.create_publisher(String, p["summary_topic"], 10)
        self.clock_pub = self.create_publisher(Clock, "/clock", 10) if p["publish_clock"] else None
        self.summary_file = open(p["summary_path"], "a") if p["summary_path"] else None
        self.robots = [SimRobot(self, name, p["seed"] + i, record_path=p["record_path"] if i == 0 else "")
                       for i, name in enumerate(names or [""])]
        self.dt = _control_period(self.robots[0].env)
        self.sim_time = 0.0

    def _spin_until(self, deadline: float, done=None) -> None:
        while (remaining := deadline - time.perf_counter()) > 0:
            if done is not None and done():
                return
            rclpy.spin_once(self, timeout_sec=min(remaining, 0.05))

    def _publish_clock(self) -> None:
        if self.clock_pub is not None:
            sec = int(self.sim_time)
            self.clock_pub.publish(Clock(clock=Time(sec=sec, nanosec=int((self.sim_time - sec) * 1e9))))

    def run(self) -> bool:
        """Every robot's episodes; True when none failed."""
        p, lockstep = self.p, self.p["mode"] == "lockstep"
        active = []
        for robot in self.robots:
            try:
                robot.wait_for_policy()
                active.append(robot)
            except EpisodeFailed as exc:
                robot.failure = str(exc)
        period = 1.0 / p["realtime_rate_hz"] if p["realtime_rate_hz"] > 0 else self.dt
        next_tick = 0.0
        while True:
            if self._next_episodes(active):
                next_tick = time.perf_counter() + period  # a new episode's first tick
            if not active:
                break
            for robot in active:
                robot.publish_observation()
            if lockstep:
                deadline = min(robot.ep.sent for robot in active) + p["action_timeout_s"]
                self._spin_until(deadline, lambda: all(robot.answered for robot in active))
            else:
                self._spin_until(next_tick)
                next_tick = max(next_tick + period, time.perf_counter())  # no catch-up bursts after a stall
            if any([robot.step(lockstep) for robot in active]):  # a list: every robot steps
                self.sim_time += self.dt
                self._publish_clock()
        for robot in self.robots:
            self.report(robot.run_summary())
            robot.flush_transitions()
        return all(robot.failure is None for robot in self.robots)

    def _next_episodes(self, active: list[SimRobot]) -> bool:
        """Each active robot whose episode ended: reported, then its next episode, or out of `active`
        when it failed or has run them all. Whether an episode started."""
        started = False
        for robot in list(active):
            while robot.ep is None or robot.ep.over:
                if robot.ep is not None:
                    self.report(robot.end_episode())
                if robot.failure is not None or len(robot.episodes) == self.p["episodes"]:
                    active.remove(robot)
                    break
                robot.start_episode()
                started = True
        return started

    def report(self, summary: dict) -> None:
        line = json.dumps(summary)
        self.summary_pub.publish(String(data=line))
        if self.summary_file is not None:
            self.summary_file.write(line + "\n")
            self.summary_file.flush()
        if summary["type"] == "episode":
            status = f"FAILED ({summary['reason']})" if summary["failed"] else "done"
            score = summary["normalized_score"]
            who = f"{summary['robot']}: " if "robot" in summary else ""
            self.get_logger().info(f"{who}episode {summary['episode']} {status}: return {summary['return']:.1f}, "
                                   f"length {summary['length']}" + (f", score {score:.1f}" if score is not None else "")
                                   + f", missed {summary['missed']}, rejected {summary['rejected']}")

    def close(self) -> None:
        for robot in self.robots:
            robot.env.close()
        if self.summary_file is not None:
            self.summary_file.close()


def main(args=None) -> int:
    """Run the bridge, then end the process here with its code: interpreter finalization would run the
    destructors of what rclpy leaves behind (DDS threads), where the policy node was seen to hang."""
    code = _run(args)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _run(args) -> int:
    rclpy.init(args=args)
    node, code = None, 2  # 2: stopped (a signal, or anything raised) before the run ended
    try:
        try:
            node = BridgeNode()
        except ValueError as exc:
            rclpy.logging.get_logger("sim_bridge").fatal(f"cannot start: {exc}")
            code = 1
        else:
            code = 0 if node.run() else 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        with exit_guard(code):  # the process ends even if DDS teardown hangs
            if node is not None:
                node.close()
                node.destroy_node()
            rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
