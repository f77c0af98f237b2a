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
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String
from std_srvs.srv import Trigger

from dmgdp_core import transition_msg
from dmgdp_core.dds import WARN_EVERY_S, exit_guard, keep_last_qos, spin_until, wait_for_peer
from dmgdp_core.goals import DESIRED_GOAL, flatten, observation_parts, register_envs, space_sizes
from dmgdp_core.scores import normalized_score, reference_scores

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
                                 "(the policy starts a new episode); empty: none"),
    "goal_topic": ("", "goal-reaching envs: publish the desired goal (std_msgs/Float64MultiArray) here before each "
                       "observation, which then lacks it; empty: the goal stays in the observation"),
    "transition_topic": ("", "publish every step (observation, action, reward, terminated, truncated, next "
                             "observation: dmgdp_core.transition_msg) here, for recording; waits for a "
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


class BridgeNode(Node):
    def __init__(self):
        super().__init__("sim_bridge")
        p = {name: self.declare_parameter(name, default, ParameterDescriptor(description=text, read_only=True)).value
             for name, (default, text) in PARAMETERS.items()}
        if p["mode"] not in MODES:
            raise ValueError(f"parameter mode must be one of {list(MODES)}, got {p['mode']!r}")
        self.p = p
        self.env = self._make_env(p["env_id"], p["max_episode_steps"], p["record_path"], list(p["record_size"]))
        self.act_dim = int(np.prod(self.env.action_space.shape))
        # a goal-reaching env's dict observation: flattened (goals.py), its desired goal apart with goal_topic
        space = self.env.observation_space
        self.parts = observation_parts(p["env_id"], space_sizes(space)) if hasattr(space, "spaces") else None
        self.dt = _control_period(self.env)
        ref = list(p["ref_scores"])
        self.ref = tuple(ref) if len(ref) == 2 else reference_scores(p["env_id"])

        qos = keep_last_qos(p["qos_reliability"], p["qos_depth"])
        self.obs_pub = self.create_publisher(Float64MultiArray, p["observation_topic"], qos)
        self.action_sub = self.create_subscription(Float64MultiArray, p["action_topic"], self._on_action, qos)
        self.summary_pub = self.create_publisher(String, p["summary_topic"], 10)
        self.clock_pub = self.create_publisher(Clock, "/clock", 10) if p["publish_clock"] else None
        self.goal_pub = (self.create_publisher(Float64MultiArray, p["goal_topic"], qos)
                         if p["goal_topic"] and self.parts else None)
        self.parts_without_goal = [part for part in self.parts or [] if part[0] != DESIRED_GOAL]
        self.transition_pub = (self.create_publisher(Float64MultiArray, p["transition_topic"],
                                                     keep_last_qos("reliable", TRANSITION_DEPTH))
                               if p["transition_topic"] else None)
        self.summary_file = open(p["summary_path"], "a") if p["summary_path"] else None
        self.reset_client = self.create_client(Trigger, p["policy_reset_service"]) if p["policy_reset_service"] else None
        self._reset_confirmed = False

        self._fresh: np.ndarray | None = None  # the valid action received since the last observation
        self._fresh_at = 0.0
        self.rejected = 0
        self.rtts_us: list[float] = []
        self.sim_time = 0.0

    @staticmethod
    def _make_env(env_id: str, max_episode_steps: int, record_path: str, size: list[int]):
        import gymnasium as gym  # the [sim] extra: loads MuJoCo, after the parameters were checked

        register_envs()
        render = {"render_mode": "rgb_array", "width": size[0], "height": size[1]} if record_path else {}
        return gym.make(env_id, max_episode_steps=max_episode_steps or None, **render)

    # ------------------------------------------------------------------ topics
    def _on_action(self, msg: Float64MultiArray) -> None:
        action = np.asarray(msg.data, dtype=np.float64)
        if action.shape != (self.act_dim,) or not np.isfinite(action).all():
            self.rejected += 1
            self.get_logger().warning(f"action rejected ({self.rejected} so far): need {self.act_dim} finite "
                                      f"values, got {action.tolist()[:8]}", throttle_duration_sec=WARN_EVERY_S)
            return
        self._fresh, self._fresh_at = action, time.perf_counter()

    def _flat(self, obs) -> np.ndarray:
        return flatten(obs, self.parts) if self.parts else np.asarray(obs, dtype=np.float64)

    def _publish_observation(self, obs) -> float:
        self._fresh = None  # anything older (a late answer, a watchdog's safe action) is not this step's
        if self.goal_pub is not None:  # the goal first: the policy needs it to act on the observation
            self.goal_pub.publish(Float64MultiArray(data=np.asarray(obs[DESIRED_GOAL], np.float64).ravel().tolist()))
            values = flatten(obs, self.parts_without_goal)
        else:
            values = self._flat(obs)
        sent = time.perf_counter()
        self.obs_pub.publish(Float64MultiArray(data=values.tolist()))
        return sent

    def _publish_clock(self) -> None:
        if self.clock_pub is not None:
            sec = int(self.sim_time)
            self.clock_pub.publish(Clock(clock=Time(sec=sec, nanosec=int((self.sim_time - sec) * 1e9))))

    def _take_fresh(self, sent: float) -> np.ndarray | None:
        action, self._fresh = self._fresh, None
        if action is not None:
            self.rtts_us.append((self._fresh_at - sent) * 1e6)
        return action

    def _spin_until(self, deadline: float, stop_on_action: bool) -> None:
        while (remaining := deadline - time.perf_counter()) > 0:
            if stop_on_action and self._fresh is not None:
                return
            rclpy.spin_once(self, timeout_sec=min(remaining, 0.05))

    def wait_for_policy(self) -> None:
        if not wait_for_peer(self, self.obs_pub, self.action_sub, self.p["discovery_timeout_s"]):
            raise EpisodeFailed(f"no policy on {self.p['observation_topic']} -> {self.p['action_topic']} "
                                f"after {self.p['discovery_timeout_s']} s")
        if self.transition_pub is not None and not spin_until(  # a recording must not miss the first steps
                self, lambda: self.transition_pub.get_subscription_count() > 0, self.p["discovery_timeout_s"]):
            raise EpisodeFailed(f"no subscriber on {self.p['transition_topic']} after "
                                f"{self.p['discovery_timeout_s']} s")

    def _publish_transition(self, episode: int, step: int, obs, action, reward, terminated, truncated, next_obs):
        """For a recording (transition_topic): the step with its observations flattened."""
        if self.transition_pub is not None:
            self.transition_pub.publish(transition_msg.encode(Float64MultiArray, MultiArrayDimension, transition_msg.Transition(
                episode, step, float(reward), bool(terminated), bool(truncated), self._flat(obs), action,
                self._flat(next_obs))))

    # ------------------------------------------------------------------ episodes
    def reset_policy(self) -> None:
        """Tell the policy that a new episode starts (its OOD pair and last action are forgotten). The
        first call waits up to discovery_timeout_s for the service, later ones action_timeout_s."""
        if self.reset_client is None:
            return
        name = self.p["policy_reset_service"]
        wait = self.p["action_timeout_s"] if self._reset_confirmed else self.p["discovery_timeout_s"]
        if not self.reset_client.wait_for_service(timeout_sec=wait):
            raise EpisodeFailed(f"no answer from the policy: no service {name} within {wait} s")
        future = self.reset_client.call_async(Trigger.Request())
        rclpy.spin_until_future_complete(self, future, timeout_sec=self.p["action_timeout_s"])
        if not (future.done() and future.result().success):
            raise EpisodeFailed(f"no answer from the policy: {name} did not confirm the new episode "
                                f"within {self.p['action_timeout_s']} s")
        self._reset_confirmed = True

    def run_episode(self, episode: int) -> dict:
        seed = self.p["seed"] + episode
        obs, _ = self.env.reset(seed=seed)
        total, steps, missed, rejected_before = 0.0, 0, 0, self.rejected
        terminated = truncated = success = False
        failure = None
        try:
            self.reset_policy()
        except EpisodeFailed as exc:  # recorded as a failed episode, like a missing action
            failure = str(exc)
        started = time.perf_counter()
        action = np.zeros(self.act_dim)  # realtime: applied until the first answer arrives
        period = 1.0 / self.p["realtime_rate_hz"] if self.p["realtime_rate_hz"] > 0 else self.dt
        next_tick = time.perf_counter() + period
        frames = [self.env.render()] if self.p["record_path"] and episode == 0 else None
        while failure is None and not (terminated or truncated):
            sent = self._publish_observation(obs)
            if self.p["mode"] == "lockstep":
                self._spin_until(sent + self.p["action_timeout_s"], stop_on_action=True)
                fresh = self._take_fresh(sent)
                if fresh is None:
                    failure = f"no valid action within {self.p['action_timeout_s']} s at step {steps}"
                    break
                action = fresh
            else:
                self._spin_until(next_tick, stop_on_action=False)
                next_tick = max(next_tick + period, time.perf_counter())  # no catch-up bursts after a stall
                fresh = self._take_fresh(sent)
                if fresh is None:
                    missed += 1
                else:
                    action = fresh
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            success = success or bool(info.get("success", False))
            self._publish_transition(episode, steps, obs, action, reward, terminated, truncated, next_obs)
            obs = next_obs
            total += float(reward)
            steps += 1
            self.sim_time += self.dt
            self._publish_clock()
            if frames is not None:
                frames.append(self.env.render())
        if frames is not None:
            self._write_recording(frames)
        score = normalized_score(total, self.ref)
        return {"type": "episode", "episode": episode, "seed": seed, "return": total, "length": steps,
                "normalized_score": score, "terminated": bool(terminated), "truncated": bool(truncated),
                "failed": failure is not None, "reason": failure, "missed": missed,
                **({"success": success} if self.parts else {}),
                "rejected": self.rejected - rejected_before, "wall_s": time.perf_counter() - started}

    def _write_recording(self, frames: list[np.ndarray]) -> None:
        """Atomically: a half-written video is never left under the requested name."""
        import imageio.v2 as imageio  # only with record_path

        path = self.p["record_path"]
        root, ext = os.path.splitext(path)
        tmp = f"{root}.partial{ext}"
        fps = 1.0 / self.dt
        if ext.lower() == ".gif":
            imageio.mimsave(tmp, frames, duration=1000.0 * self.dt, loop=0)
        else:
            imageio.mimsave(tmp, frames, fps=fps, macro_block_size=8)
        os.replace(tmp, path)
        self.get_logger().info(f"recorded episode 0 ({len(frames)} frames at {fps:.0f} fps) to {path}")

    def run(self) -> bool:
        """All episodes; True when none failed."""
        episodes, steps, wall = [], 0, 0.0
        failure = None
        try:
            self.wait_for_policy()
        except EpisodeFailed as exc:
            failure = str(exc)
        for k in range(self.p["episodes"] if failure is None else 0):
            summary = self.run_episode(k)
            episodes.append(summary)
            steps, wall = steps + summary["length"], wall + summary["wall_s"]
            self._report(summary)
            if summary["failed"]:
                failure = summary["reason"]
                break
        rtts = np.asarray(self.rtts_us) if self.rtts_us else np.asarray([np.nan])
        self._report({"type": "run", "env_id": self.p["env_id"], "mode": self.p["mode"],
                      "episodes": len(episodes), "failed": failure is not None, "reason": failure,
                      "steps": steps, "steps_per_s": steps / wall if wall > 0 else 0.0,
                      "rtt_p50_us": float(np.percentile(rtts, 50)), "rtt_p99_us": float(np.percentile(rtts, 99)),
                      "rejected": self.rejected, "missed": sum(e["missed"] for e in episodes)})
        self._flush_transitions()
        return failure is None

    def _flush_transitions(self) -> None:
        """Before the process (and its writer's history) goes: every transition acknowledged by the
        recorder. Matching is discovered on each side on its own, and a short run can end before the
        recorder's side has matched this writer (a 28-step run under load lost all its transitions)."""
        if self.transition_pub is None:
            return
        if not self.transition_pub.wait_for_all_acked(Duration(seconds=self.p["discovery_timeout_s"])):
            self.get_logger().warning(f"not every transition on {self.p['transition_topic']} was acknowledged "
                                      f"within {self.p['discovery_timeout_s']} s: the recording may miss some")

    def _report(self, summary: dict) -> None:
        line = json.dumps(summary)
        self.summary_pub.publish(String(data=line))
        if self.summary_file is not None:
            self.summary_file.write(line + "\n")
            self.summary_file.flush()
        if summary["type"] == "episode":
            status = f"FAILED ({summary['reason']})" if summary["failed"] else "done"
            score = summary["normalized_score"]
            self.get_logger().info(f"episode {summary['episode']} {status}: return {summary['return']:.1f}, "
                                   f"length {summary['length']}" + (f", score {score:.1f}" if score is not None else "")
                                   + f", missed {summary['missed']}, rejected {summary['rejected']}")

    def close(self) -> None:
        self.env.close()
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
