"""`dmgdp closed-loop`: the policy node and the MuJoCo bridge as two processes, talking over DDS.

The policy node runs exactly as it would on a robot (event mode, the model's noise seeded by
--seed); the bridge resets episode k with seed + k. So in lockstep the returns equal those of
`dmgdp eval MODEL.onnx --seed S` in one process: the transport adds nothing and loses nothing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dmgdp_runtime.runtime import PolicyRuntime

from .bag import META_ENV_ID, META_MODEL_SHA256, META_SEED, META_TRANSITION_TOPIC, BagRecorder
from dmgdp_runtime.node_params import ros_args
from dmgdp_runtime.scores import sample_std
from dmgdp_runtime.processes import loopback_ros_env, start_child, stop_process
from dmgdp_runtime.rollout import evaluate_model

BIN = Path(sys.executable).parent
TRANSITION_TOPIC = "/transition"
# what --record-bag records: the node's input and output, the bridge's steps, sim time, the node's info
BAG_TOPICS = {"/observation": "std_msgs/msg/Float64MultiArray", "/action": "std_msgs/msg/Float64MultiArray",
              TRANSITION_TOPIC: "std_msgs/msg/Float64MultiArray", "/clock": "rosgraph_msgs/msg/Clock",
              "/policy_node/policy_info": "diagnostic_msgs/msg/DiagnosticArray"}  # each: a message per step
GATE_DIAGNOSTICS_PERIOD_S = 0.1  # while recording: how soon the node's matched-reader counts reach the gate


BRIDGE_LAYOUTS = ("one", "per-robot")  # bridge processes of a fleet closed loop


class ClosedLoopError(RuntimeError):
    """A process died, an episode failed, or the run was interrupted."""


@dataclass
class ClosedLoopResult:
    episodes: list[dict]
    run: dict
    problems: list[str]
    stopped_by: int | None = None  # the signal that stopped the run early

    def summary(self) -> dict:
        """Means over the completed episodes only; a failed (partial) episode is listed, not averaged in."""
        completed = [e for e in self.episodes if not e["failed"]]
        returns = [e["return"] for e in completed]
        scores = [e["normalized_score"] for e in completed if e["normalized_score"] is not None]
        return {"returns": returns, "lengths": [e["length"] for e in completed],
                "failed_episodes": [{k: e[k] for k in ("episode", "return", "length", "reason")}
                                    for e in self.episodes if e["failed"]],
                "return_mean": float(np.mean(returns)) if returns else None,
                "return_std": sample_std(returns) if returns else None,
                "normalized_score_mean": float(np.mean(scores)) if scores else None,
                "normalized_score_std": sample_std(scores) if scores else None,
                **{k: self.run.get(k) for k in ("rtt_p50_us", "rtt_p99_us", "rejected", "missed", "steps_per_s",
                                                "mode", "env_id")},
                **({"success_rate": float(np.mean([e["success"] for e in completed]))}
                   if completed and "success" in completed[0] else {}),
                "ok": not self.problems, "problems": self.problems, "stopped_by": self.stopped_by}


def run_closed_loop(model: str | Path, env_id: str | None = None, episodes: int = 3, mode: str = "lockstep",
                    seed: int = 0, max_episode_steps: int | None = None, action_timeout_s: float = 5.0,
                    log_dir: str | Path | None = None, rate_hz: float | None = None, record: str | Path | None = None,
                    expect_sha256: str | None = None, record_bag: str | Path | None = None, robots: int = 1,
                    bridges: str = "one", echo=print) -> ClosedLoopResult | FleetResult:
    """One policy node and `robots` simulated robots. With several, the node serves them as a fleet
    (robot i under /robot<i>, its noise seeded seed + i, its episodes reset with seed + i + k): robot i's
    returns then equal those of a single-robot run with seed + i. `bridges`: "one" bridge process steps
    every robot's environment, or "per-robot" starts a bridge process each (reports/fleet-bridges)."""
    runtime = PolicyRuntime(model, expect_sha256=expect_sha256)  # refuses a bad model before any process starts
    env_id = env_id or runtime.env_id
    if not env_id:
        raise ValueError(f"model {model} names no environment; pass --env")
    if robots < 1:
        raise ValueError(f"--robots must be >= 1, got {robots}")
    if record_bag and robots > 1:
        raise ValueError("--record-bag records a single robot's run; leave --robots at 1")
    if bridges not in BRIDGE_LAYOUTS:
        raise ValueError(f"--bridges must be one of {BRIDGE_LAYOUTS}, got {bridges!r}")
    log_dir = Path(log_dir or tempfile.mkdtemp(prefix="dmgdp-closed-loop-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    names = [f"robot{i}" for i in range(robots)] if robots > 1 else [""]
    # per bridge process: the robots it steps and its summary file
    if bridges == "one" or robots == 1:
        processes = [names]
        summary_paths = [log_dir / "episodes.jsonl"]
    else:
        processes = [[name] for name in names]
        summary_paths = [log_dir / f"episodes_{name}.jsonl" for name in names]
    for path in summary_paths:
        path.unlink(missing_ok=True)
    env = loopback_ros_env()
    env.setdefault("MUJOCO_GL", "egl")  # offscreen rendering for --record (no display needed)
    ref = list(runtime.ref_scores) if runtime.ref_scores else [0.0]
    goal_topic = "goal" if runtime.observation_parts else ""  # a goal-reaching model
    node_params = dict(model_path=str(Path(model).resolve()), seed=seed, qos_depth=1,
                       # lockstep pauses between episodes must not look like a dead robot
                       observation_timeout_s=max(2.0 * action_timeout_s, 1.0))
    if robots > 1:
        node_params["robots"] = names
    if goal_topic:
        node_params["goal_topic"] = goal_topic
    if expect_sha256:  # the node checks the file itself too: it is what a robot would run
        node_params["model_sha256"] = expect_sha256
    node_cmd = [str(BIN / "policy_node"), *ros_args(**node_params)]
    goal_topic = ["-p", f"goal_topic:={goal_topic}"] if goal_topic else []

    def bridge_cmd(i: int, robot_names: list[str]) -> list[str]:
        first = names.index(robot_names[0])  # robot j is seeded seed + j, in whichever process
        command = [str(BIN / "sim_bridge"), "--ros-args", "-p", f"env_id:={env_id}", "-p", f"mode:={mode}",
                   "-p", f"episodes:={episodes}", "-p", f"seed:={seed + first}",
                   "-p", f"max_episode_steps:={max_episode_steps or runtime.max_episode_steps or 0}",
                   "-p", f"summary_path:={summary_paths[i]}", "-p", f"action_timeout_s:={action_timeout_s}",
                   "-p", f"ref_scores:=[{','.join(str(float(v)) for v in ref)}]",
                   # only one /clock: the bridges' sim times differ
                   "-p", f"publish_clock:={'true' if i == 0 else 'false'}", *goal_topic]
        if len(robot_names) > 1:  # one process, several robots
            command += ["-p", f"robots:=[{','.join(robot_names)}]",
                        "-p", "policy_reset_service:=/policy_node/{robot}/reset"]
        else:  # a new episode for the node too
            name = robot_names[0]
            command += ["-p", f"policy_reset_service:=/policy_node/{name + '/' if name else ''}reset"]
            if name:
                command += ["-r", f"__ns:=/{name}", "-r", f"__node:=sim_bridge_{name}"]
        if rate_hz is not None:  # else the bridge steps at the environment's control rate
            command += ["-p", f"realtime_rate_hz:={float(rate_hz)}"]
        if record and i == 0:  # rcl cannot parse an empty `-p name:=`
            command += ["-p", f"record_path:={Path(record).resolve()}"]
        if record_bag:
            command += ["-p", f"transition_topic:={TRANSITION_TOPIC}"]
        return command

    recorder = None
    if record_bag:  # started before the nodes; the bridge waits for it on the transition topic
        node_cmd += ["-p", "publish_info:=true", "-p", f"diagnostics_period_s:={GATE_DIAGNOSTICS_PERIOD_S}"]
        os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
        recorder = BagRecorder(record_bag, BAG_TOPICS, {
            META_ENV_ID: env_id, META_MODEL_SHA256: runtime.sha256, META_SEED: str(seed),
            META_TRANSITION_TOPIC: TRANSITION_TOPIC}, gate_topic=TRANSITION_TOPIC,
            gate_when=("diagnostic_msgs/msg/DiagnosticArray", "/diagnostics", _node_sends_to_recorder))
    echo(f"closed loop: {Path(model).name} on {env_id}, {episodes} episode(s)"
         + (f" x {robots} robots" if robots > 1 else "") + f", {mode}, seed {seed}, "
         f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, logs in {log_dir}")
    problems: list[str] = []
    # SIGTERM (a supervisor stopping us) ends the run like Ctrl-C: the finally below stops all nodes, and
    # a second signal meanwhile changes nothing. Killed outright, we cannot: the children then get
    # SIGTERM from the kernel (start_child).
    stop = _FirstSignal()
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    with ExitStack() as logs:
        node_log = logs.enter_context(open(log_dir / "policy_node.log", "w"))
        node = start_child(node_cmd, env=env, stdout=node_log, stderr=subprocess.STDOUT)
        children = []
        try:
            for i, robot_names in enumerate(processes):
                own = robot_names[0] if len(processes) > 1 else ""
                bridge_log = logs.enter_context(open(log_dir / f"sim_bridge{'_' + own if own else ''}.log", "w"))
                children.append(start_child(bridge_cmd(i, robot_names), env=env, stdout=bridge_log,
                                            stderr=subprocess.STDOUT))
            problems += _supervise(node, children, summary_paths, processes, echo)
        except KeyboardInterrupt:
            problems.append(f"stopped by {signal.Signals(stop.signum or signal.SIGINT).name}")
        finally:
            for bridge in children:
                stop_process(bridge)
            stop_process(node)
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    records = {name: [] for name in names}  # each robot's summary records, from whichever bridge stepped it
    for path, robot_names in zip(summary_paths, processes):
        for line in path.read_text().splitlines() if path.exists() else []:
            record = json.loads(line)
            records[_robot_of(record, robot_names)].append(record)
    results = [_result(records[name], name) for name in names]
    for result in results:
        result.stopped_by = stop.signum
    if recorder is not None:
        problems += _close_bag(recorder, results[0].run.get("steps", 0), echo)
    if robots == 1:
        results[0].problems[:0] = problems
        return results[0]
    return FleetResult(names, results, problems)


def _result(records: list[dict], name: str) -> ClosedLoopResult:
    """One robot's result from its summary records (the bridge writes a "robot" key where it steps several)."""
    episodes_done = [r for r in records if r["type"] == "episode"]
    run = next((r for r in records if r["type"] == "run"), {})
    who = f"{name}: " if name else ""
    problems = [f"{who}episode {e['episode']} failed: {e['reason']}" for e in episodes_done if e["failed"]]
    if run.get("reason") and not episodes_done:
        problems.append(who + run["reason"])
    return ClosedLoopResult(episodes_done, run, problems)


@dataclass
class FleetResult:
    """A fleet's closed loop: one ClosedLoopResult per robot."""
    names: list[str]
    robots: list[ClosedLoopResult]
    problems: list[str]

    def summary(self) -> dict:
        per_robot = [{"robot": name, **result.summary()} for name, result in zip(self.names, self.robots)]
        problems = self.problems + [p for result in self.robots for p in result.problems]
        returns = [r for s in per_robot for r in s["returns"]]
        return {"robots": per_robot, "return_mean": float(np.mean(returns)) if returns else None,
                "ok": not problems, "problems": problems, "stopped_by": self.robots[0].stopped_by}


def _node_sends_to_recorder(diagnostics) -> bool:
    """The policy node's own count of its matched readers: the bridge and the recorder on the actions, the
    recorder on policy_info. Until then the first steps' actions would reach the bridge but not the bag."""
    for status in diagnostics.status:
        values = {kv.key: kv.value for kv in status.values}
        if "info_subscribers" in values:
            try:
                return int(values["action_subscribers"]) >= 2 and int(values["info_subscribers"]) >= 1
            except (KeyError, ValueError):  # another node's /diagnostics: not the answer awaited
                continue
    return False


def _close_bag(recorder: BagRecorder, steps: int, echo) -> list[str]:
    """Wait (briefly) until the bag holds a message per step on every topic, then write it. Only missing
    transitions fail the run: they are the dataset; the others are the nodes' own topics at their QoS."""
    recorder.wait_for({topic: steps for topic in BAG_TOPICS}, timeout_s=10.0)
    recorder.close()  # takes what is still arriving: count only after it
    counts = ", ".join(f"{topic} {recorder.counts[topic]}" for topic in BAG_TOPICS)
    echo(f"bag {recorder.path}: {counts} messages")
    short = [topic for topic in BAG_TOPICS if recorder.counts[topic] < steps]
    for topic in short:
        echo(f"  warning: {topic}: {recorder.counts[topic]} of the {steps} steps' messages were recorded")
    if TRANSITION_TOPIC not in short:
        return []
    return [f"the bag holds {recorder.counts[TRANSITION_TOPIC]} of the {steps} transitions the bridge published"]


class _FirstSignal:
    """A SIGINT / SIGTERM handler: the first ends the run (a KeyboardInterrupt where the run is), later
    ones are only noted, so that stopping the children is never cut short."""

    def __init__(self):
        self.signum: int | None = None

    def __call__(self, signum, frame):
        if self.signum is None:
            self.signum = signum
            raise KeyboardInterrupt(f"signal {signum}")


def _robot_of(record: dict, robot_names: list[str]) -> str:
    """Which robot a bridge's summary record is of: its "robot" key where the bridge steps several."""
    return record.get("robot", robot_names[0])


def _supervise(node: subprocess.Popen, bridges: list[subprocess.Popen], summary_paths: list[Path],
               processes: list[list[str]], echo) -> list[str]:
    """Wait for the bridges to finish; a policy node that dies first is a failure of the run.
    processes[i]: the robots that bridges[i] steps, writing summary_paths[i]."""
    reported = [0] * len(bridges)

    def echo_new():
        for i, (path, robot_names) in enumerate(zip(summary_paths, processes)):
            reported[i] = _echo_new_episodes(path, reported[i], robot_names, echo)

    while True:
        echo_new()
        if all(bridge.poll() is not None for bridge in bridges):
            echo_new()
            return [f"sim_bridge{' ' + robot_names[0] if len(robot_names) == 1 and robot_names[0] else ''} exited "
                    f"with code {bridge.returncode}" for bridge, robot_names in zip(bridges, processes)
                    if bridge.returncode != 0]
        if node.poll() is not None:
            # give the bridges their action timeout to record the failed episode, then stop them
            problems = [f"policy_node died (exit code {node.returncode})"]
            for bridge in bridges:
                try:
                    bridge.wait(30)
                except subprocess.TimeoutExpired:
                    pass
            echo_new()
            return problems
        time.sleep(0.1)


def _echo_new_episodes(path: Path, reported: int, robot_names: list[str], echo) -> int:
    if not path.exists():
        return reported
    lines = path.read_text().splitlines()
    for line in lines[reported:]:
        record = json.loads(line)
        name = _robot_of(record, robot_names)
        if record["type"] == "episode":
            score = record["normalized_score"]
            echo(f"  {name + ' ' if name else ''}episode {record['episode']}: return {record['return']:.1f}, length {record['length']}"
                 + (f", normalised score {score:.1f}" if score is not None else "")
                 + (f"  FAILED: {record['reason']}" if record["failed"] else ""))
    return len(lines)


def print_summary(s: dict, echo=print) -> None:
    if "robots" in s:  # a fleet: each robot's, then the problems of all
        for robot in s["robots"]:
            echo(f"{robot['robot']}:")
            print_summary({**robot, "problems": []}, lambda line: echo("  " + line))
        for problem in s["problems"]:
            echo(f"problem: {problem}")
        return
    if s["returns"]:
        score = s["normalized_score_mean"]
        echo(f"return {s['return_mean']:.1f} +- {s['return_std']:.1f} over {len(s['returns'])} episode(s)"
             + (f", normalised score {score:.1f} +- {s['normalized_score_std']:.1f}" if score is not None else ""))
        if s.get("rtt_p50_us") is not None:  # the bridge's run record: absent where the run was stopped
            echo(f"round trip p50 {s['rtt_p50_us']:.0f} us, p99 {s['rtt_p99_us']:.0f} us; "
                 f"{s['steps_per_s']:.0f} env steps/s; rejected {s['rejected']}, missed {s['missed']}")
    for problem in s["problems"]:
        echo(f"problem: {problem}")


def bench_closed_loop(model: str | Path, env_id: str | None = None, episodes: int = 3, realtime_episodes: int = 10,
                      rate_hz: float | None = None, seed: int = 0) -> dict:
    """Lockstep steps/s over topics next to the in-process runtime's, and the realtime missed-step rate."""
    quiet = lambda *_: None  # noqa: E731
    in_process = evaluate_model(str(model), episodes, seed, env_id).summary()
    lockstep = run_closed_loop(model, env_id, episodes, "lockstep", seed, echo=quiet).summary()
    realtime = run_closed_loop(model, env_id, realtime_episodes, "realtime", seed, rate_hz=rate_hz,
                               echo=quiet).summary()
    if not (lockstep["ok"] and realtime["ok"]):
        raise ClosedLoopError(f"closed loop failed: {lockstep['problems'] + realtime['problems']}")
    steps = sum(realtime["lengths"])
    return {"model": str(model), "env_id": lockstep["env_id"],
            "in_process_steps_per_s": in_process["steps_per_s"], "lockstep_steps_per_s": lockstep["steps_per_s"],
            "lockstep_over_in_process": lockstep["steps_per_s"] / in_process["steps_per_s"],
            "lockstep_returns_equal": lockstep["returns"] == in_process["returns"],
            "lockstep_rtt_p50_us": lockstep["rtt_p50_us"], "lockstep_rtt_p99_us": lockstep["rtt_p99_us"],
            "realtime_rate_hz": rate_hz, "realtime_steps_per_s": realtime["steps_per_s"],
            "realtime_steps": steps, "realtime_missed": realtime["missed"],
            "realtime_missed_fraction": realtime["missed"] / steps if steps else None}


def print_bench_closed_loop(r: dict, echo=print) -> None:
    echo(f"{r['env_id']}: in-process runtime {r['in_process_steps_per_s']:.0f} steps/s, lockstep over topics "
         f"{r['lockstep_steps_per_s']:.0f} steps/s ({r['lockstep_over_in_process']:.2f}x), returns equal: "
         f"{r['lockstep_returns_equal']}; round trip p50 {r['lockstep_rtt_p50_us']:.0f} us, "
         f"p99 {r['lockstep_rtt_p99_us']:.0f} us")
    echo(f"realtime at {r['realtime_steps_per_s']:.1f} steps/s: {r['realtime_missed']} of {r['realtime_steps']} "
         f"steps without a fresh action ({100 * (r['realtime_missed_fraction'] or 0):.3f} %)")
    echo(json.dumps(r))
