"""How the policy node turns observations into inferences: one robot at once, a fleet in batches
(event mode, within `batch_window_s`), or at a fixed rate (timer mode); each row with its robot's own
noise stream and OOD pair."""

from __future__ import annotations

import time

import numpy as np

from dmgdp_runtime.dds import WARN_EVERY_S

from .robot import Robot


class Batching:
    """Mixed into PolicyNode: reads `self.p`, `self.robots`, `self.runtime`, `self._pending`,
    `self._batch_timer`, `self.counters` and `self.lock` (never held during inference)."""

    def request_inference(self, robot: Robot) -> None:
        """Event mode: a robot's new observation. A single robot is served at once; a fleet batches the
        robots whose observations arrive within batch_window_s (at once when every armed robot has one)."""
        if not self.p.robots or self.batch_window() <= 0:
            self._infer([robot])
            return
        if not self._pending:
            self._batch_timer.reset()
        if robot not in self._pending:
            self._pending.append(robot)
        if all(r in self._pending for r in self.robots if r.serving()):
            self._flush()

    def batch_window(self) -> float:
        """The window now: with batch_window_s -1, 0 while the model serves one row natively (reloads
        may change it)."""
        return self.p.batch_window(native=self.runtime.backend == "native")

    def _flush(self) -> None:
        self._batch_timer.cancel()
        pending, self._pending = self._pending, []
        if pending:
            self._infer(pending)

    def _on_timer(self) -> None:
        """Timer mode: one batch over the robots with a new observation; the others repeat their last
        command (or, with `resample`, infer again with new noise)."""
        fresh, repeat = [], []
        with self.lock:
            for robot in self.robots:
                if robot.serving() and robot.latest is not None:
                    (fresh if robot.new_observation or self.p.resample else repeat).append(robot)
                    robot.new_observation = False
        for robot in repeat:
            robot.repeat_last()
        if fresh:
            self._infer(fresh)
        if self.diagnostics_due:
            self.publish_diagnostics()

    def _infer(self, robots: list[Robot]) -> None:
        """One batched inference over `robots`' latest observations, each row with the robot's own stream."""
        runtime = self.runtime  # a reload may swap it meanwhile: this inference finishes on this one
        with self.lock:
            robots = [r for r in robots if r.serving() and r.latest is not None]
            requests = [(r.latest, r.latest_stamp, r.latest_sequence) for r in robots]
        if not robots:
            return
        # one robot (every event-mode inference of a natively served model): a view, not np.stack's copy
        observations = requests[0][0][None] if len(requests) == 1 else np.stack([obs for obs, _, _ in requests])
        start, start_cpu = time.perf_counter(), time.thread_time()
        try:
            out = runtime.act_streams([r.stream for r in robots], observations)
        except Exception as exc:  # onnxruntime's own types, or anything else: the robots get the safe action
            for robot in robots:
                robot.inference_failed()
            errors = sum(r.counters["inference_errors"] for r in self.robots)
            self.get_logger().error(f"inference failed ({errors} so far), published the safe action "
                                    f"({self.p.on_timeout}): "
                                    f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}",
                                    throttle_duration_sec=WARN_EVERY_S)
            return
        inference_us = (time.perf_counter() - start) * 1e6
        for robot in robots:
            robot.inference_cpu_us = (time.thread_time() - start_cpu) * 1e6
        self.counters["batches"] += 1
        for i, (robot, (_, stamp, sequence)) in enumerate(zip(robots, requests)):
            robot.deliver(out.action[i], out.q_value[i], out.ood_score[i], inference_us, runtime, stamp, sequence)
