"""Open-loop execution of a motion given in image coordinates, the way every evaluation runs it.

`Executor(task).run(motion, rand_vec, camera)` rebuilds the episode's start state from its rand_vec, maps
each state (u, v, z) back to a world hand waypoint through the stored camera, and tracks the waypoints with
a feed-forward plus proportional controller on the hand position through the env's own action interface (mocap moves of at
most 1 cm a step), with the gripper commanded from g. Nothing observed during the run feeds back into the
plan: the only feedback is the hand-position servo. Success is info["success"] == 1 at any step.

Controller (docs/data.md, "Executor"): the target at step k is the motion's hand path interpolated linearly
at waypoint index k / steps_per_waypoint, clamped to the last waypoint; the xyz action is
clip((target_k - target_{k-1}) / action_scale + kp * (target_k - hand), -1, 1): the planned displacement
fed forward (the env moves the mocap by action * action_scale) plus a proportional correction. The
gripper action is 1 - 2 g at the same index. After the last waypoint the target is held for hold_steps
steps. The run is cut at the task's horizon.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from r2diff.data import motion as motion_lib
from r2diff.data import sim
from r2diff.data.camera import Camera, render_rgbd


@dataclass(frozen=True)
class Controller:
    # Tuned on the ground-truth motions (docs/data.md): one step per waypoint keeps the expert's pace for
    # T = 100 and demos of 50-120 steps (two steps a waypoint drops push-v3 to 0%); the feed-forward term
    # halves the tracking error and is what makes grasp-and-carry tasks (assembly, hammer) replay.
    kp: float = 25.0
    steps_per_waypoint: int = 1
    hold_steps: int = 50
    feedforward: bool = True

    def __post_init__(self):
        if self.kp <= 0 or self.steps_per_waypoint < 1 or self.hold_steps < 0:
            raise ValueError(f"invalid controller settings {self}: need kp > 0, steps_per_waypoint >= 1, "
                             "hold_steps >= 0")


@dataclass
class Result:
    success: bool
    success_step: int | None
    # The task's own info["obj_to_target"] at the last step (door-open-v3 always reports 0 there).
    final_distance: float
    # ||first object (obs[4:7]) - goal|| at the last step, the same for every task (meaningless for reach,
    # whose object never moves).
    object_goal_distance: float
    steps: int
    # Mean over the run's steps of ||target - hand|| after the step, metres: how closely the hand followed.
    tracking_error: float
    frames: list[np.ndarray] = field(default_factory=list)


class Executor:
    """Replays motions for one task; keeps one env so that many episodes reuse it."""

    def __init__(self, task: str, controller: Controller = Controller(), camera_name: str | None = None,
                 image_size: int = 256):
        self.task = task
        self.controller = controller
        self.camera_name = camera_name
        self.env = sim.make_env(task, camera_name, image_size)

    def close(self) -> None:
        self.env.close()

    def plan(self, motion: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """Per-step hand targets (K, 3) and gripper actions (K,) for the whole run."""
        positions, _, g = motion_lib.decode(camera, motion)
        c = self.controller
        last = len(positions) - 1
        steps = last * c.steps_per_waypoint + c.hold_steps
        index = np.minimum(np.arange(steps) / c.steps_per_waypoint, last)
        low = np.minimum(np.floor(index).astype(int), max(last - 1, 0))
        frac = (index - low)[:, None]
        high = np.minimum(low + 1, last)
        targets = positions[low] * (1 - frac) + positions[high] * frac
        grips = motion_lib.g_to_gripper_command(g[low] * (1 - frac[:, 0]) + g[high] * frac[:, 0])
        return targets, grips

    def run(self, motion: np.ndarray, rand_vec: np.ndarray, camera: Camera, frames: int = 0) -> Result:
        """Execute `motion` from the start state `rand_vec`; `frames` > 0 keeps that many evenly spaced frames."""
        if frames and self.camera_name is None:
            raise ValueError("frames were requested but the executor was built without a camera_name")
        targets, grips = self.plan(motion, camera)
        env = self.env
        obs = sim.reset_to(env, rand_vec)
        steps = min(len(targets), env.max_path_length)
        keep = set(np.linspace(0, steps, frames).round().astype(int).tolist()) if frames else set()
        images = [render_rgbd(env, self.camera_name)[0]] if 0 in keep else []
        success_step, info, tracking = None, {}, 0.0
        for k in range(steps):
            xyz = self.controller.kp * (targets[k] - sim.hand_pos(env))
            if self.controller.feedforward and k > 0:
                xyz = xyz + (targets[k] - targets[k - 1]) / env.action_scale
            xyz = np.clip(xyz, -1.0, 1.0)
            obs, _, _, _, info = env.step(np.append(xyz, grips[k]).astype(np.float32))
            tracking += float(np.linalg.norm(targets[k] - sim.hand_pos(env)))
            if success_step is None and info["success"] >= 1:
                success_step = k + 1
            if k + 1 in keep:
                images.append(render_rgbd(env, self.camera_name)[0])
        return Result(success_step is not None, success_step, float(info.get("obj_to_target", np.nan)),
                      float(np.linalg.norm(sim.object_pos(obs) - sim.goal_pos(env))), steps, tracking / max(steps, 1), images)


def frame_strip(frames: list[np.ndarray]) -> np.ndarray:
    """Frames side by side with a 2-pixel white gap."""
    if not frames:
        raise ValueError("no frames to put in a strip")
    height = frames[0].shape[0]
    gap = np.full((height, 2, 3), 255, dtype=np.uint8)
    parts = []
    for frame in frames:
        parts += [frame, gap]
    return np.concatenate(parts[:-1], axis=1)
