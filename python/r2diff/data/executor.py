"""Open-loop execution of a motion given in image coordinates, the way every evaluation runs it.

Mode "commanded" (the default for datasets of schema 2, whose motions follow the mocap, the position the
expert commanded): the mocap is moved along the motion at the demonstration's own pace, `duration` env steps
for the whole motion (the demo's length L; one waypoint a step when not given), each step sending the gripper
command of the instant it starts from, as the expert's action did. It reproduces what the expert's actions
did: 987 of 1000 test replays over the 50 tasks (docs/results/replay-all.md). The modes below serve motions that follow the hand (schema 1).

`Executor(task).run(motion, rand_vec, camera)` rebuilds the episode's start state from its rand_vec, maps
each state (u, v, z) back to a world hand waypoint through the stored camera, and tracks the waypoints with
a feed-forward plus proportional controller on the hand position through the env's own action interface (mocap moves of at
most 1 cm a step), with the gripper commanded from g. Nothing observed during the run feeds back into the
plan: the only feedback is the hand-position servo. Success is info["success"] == 1 at any step.

Mode "hand" (docs/data.md, "Executor"): the target at step k is the motion's hand path interpolated linearly
at waypoint index k / steps_per_waypoint, clamped to the last waypoint; the xyz action is
clip((target_k - target_{k-1}) / action_scale + kp * (target_k - hand), -1, 1): the planned displacement
fed forward (the env moves the mocap by action * action_scale) plus a proportional correction. The
gripper action is 1 - 2 g at the same index. After the last waypoint the target is held for hold_steps
steps. The run is cut at the task's horizon.

Controller mode "mocap" (docs/data.md, "Executor"): the stored motion is the hand's path, but the expert moved
the mocap, which the welded hand trails by centimetres while it moves. This mode commands the mocap where it
must be for the hand to follow the path (a linear lag model of the path's velocities, fitted on expert
re-runs), plus an integral of the hand's tracking error, and advances the plan at half pace while the hand
is more than advance_tolerance from its target (reach-then-advance). 768 -> 886 of 1000 test replays over
the 50 tasks (docs/results/replay-all.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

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
    # "hand": P + feed-forward on the hand (kp, feedforward). "mocap": the mocap commanded through the lag
    # model, mocap_k = lead_k + offset_k + correction_gain * (target_k - hand_k), lead_k the next target plus
    # the lag model's offset (LAG_COEF below) on the path's velocities around it, where
    # offset integrates the tracking error by integral_gain a step, clamped to +-offset_limit per axis while
    # the path runs and unclamped during the hold (a pushing force that contact tasks need; the clamp keeps
    # it from winding up against the table). The mocap gains were chosen on train episodes of 25 tasks.
    mode: str = "auto"
    correction_gain: float = 0.05
    integral_gain: float = 0.25
    offset_limit: float = 0.02
    # mocap mode: while |target - hand| > advance_tolerance (m) the plan's clock runs at slow_rate of its
    # pace (targets, gripper and the lag model's velocities follow it); None keeps the fixed pace.
    advance_tolerance: float | None = 0.005
    slow_rate: float = 0.5

    def __post_init__(self):
        if self.kp <= 0 or self.steps_per_waypoint < 1 or self.hold_steps < 0:
            raise ValueError(f"invalid controller settings {self}: need kp > 0, steps_per_waypoint >= 1, "
                             "hold_steps >= 0")
        if self.mode not in CONTROLLER_MODES:
            raise ValueError(f"controller mode must be one of {CONTROLLER_MODES}, got {self.mode!r}")
        if min(self.correction_gain, self.integral_gain, self.offset_limit) < 0 or not 0 < self.slow_rate <= 1 or \
                (self.advance_tolerance is not None and self.advance_tolerance <= 0):
            raise ValueError(f"invalid controller settings {self}: need correction_gain, integral_gain, offset_limit "
                             ">= 0, slow_rate in (0, 1], advance_tolerance > 0 or None")


CONTROLLER_MODES = ("auto", "commanded", "hand", "mocap")
# The modes that can execute a motion following each point; "auto" takes the first.
MODES_FOR_POINT = {"mocap": ("commanded",), "hand": ("hand", "mocap")}
# The hand-mocap lag: mocap_n - hand_n ~= sum_j LAG_COEF[j] v_{n + LAG_OFFSETS[j]} + LAG_BIAS, v_m = hand_m -
# hand_{m-1}: least squares over expert re-runs (3 train episodes of each of 14 tasks); it leaves a median
# residual of 1.4-1.8 cm in free motion against 2.6-6.5 cm for no model (docs/data.md).
LAG_OFFSETS = (-1, 0, 1, 2, 3, 4)
LAG_COEF = (2.441, -1.504, 1.891, 1.02, -0.55, 1.533)
LAG_BIAS = (0.0, 0.010, -0.002)


@dataclass
class Result:
    success: bool  # info["success"] at any step, Meta-World's (and the paper's) measure
    success_step: int | None
    # The task's own info["obj_to_target"] at the last step (door-open-v3 always reports 0 there).
    final_distance: float
    # ||first object (obs[4:7]) - goal|| at the last step, the same for every task (meaningless for reach,
    # whose object never moves).
    object_goal_distance: float
    steps: int
    # Mean over the run's steps of ||target - tracked point|| after the step, metres: how closely the point the
    # motion follows (the hand, or in mode commanded the mocap, which lags the plan only where the env's 1 cm a
    # step limit binds) followed the plan.
    tracking_error: float
    frames: list[np.ndarray] = field(default_factory=list)
    # info["success"] at the last step: the motion ends where the task is done. Success at any step also counts a
    # motion that only passes through the goal region, which a jittery motion does more often by chance. Not a
    # measure for every task: some report success only transiently (sweep-into-v3's expert ends without it).
    final_success: bool = False


class Executor:
    """Replays motions for one task; keeps one env so that many episodes reuse it."""

    def __init__(self, task: str, controller: Controller = Controller(), camera_name: str | None = None,
                 image_size: int = 256, motion_point: str = "hand"):
        if motion_point not in MODES_FOR_POINT:
            raise ValueError(f"motion_point must be one of {tuple(MODES_FOR_POINT)}, got {motion_point!r}")
        allowed = MODES_FOR_POINT[motion_point]
        if controller.mode == "auto":
            controller = replace(controller, mode=allowed[0])
        elif controller.mode not in allowed:
            raise ValueError(f"controller mode {controller.mode!r} cannot execute motions that follow the "
                             f"{motion_point}; use {' or '.join(allowed)}")
        self.task = task
        self.motion_point = motion_point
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

    def run(self, motion: np.ndarray, rand_vec: np.ndarray, camera: Camera, frames: int = 0,
            duration: float | None = None) -> Result:
        """Execute `motion` from the start state `rand_vec`; `frames` > 0 keeps that many evenly spaced frames.
        `duration`: env steps the whole motion spans in mode commanded (the demo's length; None: one waypoint a
        step); the hand modes pace by steps_per_waypoint."""
        if frames and self.camera_name is None:
            raise ValueError("frames were requested but the executor was built without a camera_name")
        if duration is not None and not (np.isfinite(duration) and duration > 0):
            raise ValueError(f"duration must be a positive number of steps, got {duration}")
        if self.controller.mode == "commanded":
            return self._run_commanded(motion, rand_vec, camera, frames, duration)
        if self.controller.mode == "mocap":
            return self._run_mocap(motion, rand_vec, camera, frames)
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
        return self._result(obs, info, success_step, steps, tracking, images)

    def _run_mocap(self, motion: np.ndarray, rand_vec: np.ndarray, camera: Camera, frames: int) -> Result:
        """Mode "mocap": the plan runs on a clock tau (waypoints), one waypoint per steps_per_waypoint steps, or
        slow_rate of that while the hand lags; the lag model reads the path's velocities on the same clock."""
        positions, _, g = motion_lib.decode(camera, motion)
        c, env = self.controller, self.env
        last = len(positions) - 1
        obs = sim.reset_to(env, rand_vec)
        shots = [render_rgbd(env, self.camera_name)[0]] if frames else []
        offset, tau, held, k, success_step, info, tracking = np.zeros(3), 0.0, 0, 0, None, {}, 0.0
        pace = 1.0 / c.steps_per_waypoint
        span = np.arange(min(LAG_OFFSETS) - 1, max(LAG_OFFSETS) + 1)
        while k < env.max_path_length and (tau < last or held < c.hold_steps):
            target = _at(positions, tau)
            error = target - sim.hand_pos(env)
            lagging = c.advance_tolerance is not None and tau < last and np.linalg.norm(error) > c.advance_tolerance
            rate = pace * c.slow_rate if lagging else pace
            if tau >= last:
                offset = offset + c.integral_gain * error
                held += 1
            else:
                offset = np.clip(offset + c.integral_gain * error, -c.offset_limit, c.offset_limit)
            v = np.diff(_at(positions, tau + rate * (span + 1)), axis=0)  # v[i]: the step into waypoint time k + 1 + span[i + 1]
            lead = _at(positions, tau + rate) + np.asarray(LAG_BIAS) + sum(w * v[j - min(LAG_OFFSETS)] for w, j in zip(LAG_COEF, LAG_OFFSETS))
            xyz = np.clip((lead + offset + c.correction_gain * error - env.data.mocap_pos[0]) / env.action_scale, -1.0, 1.0)
            grip = motion_lib.g_to_gripper_command(_at(g, tau))
            obs, _, _, _, info = env.step(np.append(xyz, grip).astype(np.float32))
            tracking += float(np.linalg.norm(target - sim.hand_pos(env)))
            tau += rate
            k += 1
            if success_step is None and info["success"] >= 1:
                success_step = k
            if frames:
                shots.append(render_rgbd(env, self.camera_name)[0])
        images = [shots[i] for i in np.linspace(0, k, frames).round().astype(int)] if frames else []
        return self._result(obs, info, success_step, k, tracking, images)

    def _result(self, obs, info: dict, success_step: int | None, steps: int, tracking: float,
                images: list[np.ndarray]) -> Result:
        """The run's outcome from its last observation and info and the summed tracking error."""
        return Result(success_step is not None, success_step, float(info.get("obj_to_target", np.nan)),
                      float(np.linalg.norm(sim.object_pos(obs) - sim.goal_pos(self.env))), steps, tracking / max(steps, 1),
                      images, bool(info.get("success", 0) >= 1))

    def _run_commanded(self, motion: np.ndarray, rand_vec: np.ndarray, camera: Camera, frames: int,
                       duration: float | None) -> Result:
        """Mode "commanded": step k moves the mocap to the motion at waypoint time (k + 1) / pace, pace the steps
        a waypoint (duration / (T - 1)), and sends the gripper command of waypoint time k / pace, as the
        expert's action at state k did; then the last waypoint is held for hold_steps steps."""
        positions, _, g = motion_lib.decode(camera, motion)
        c, env = self.controller, self.env
        last = len(positions) - 1
        pace = c.steps_per_waypoint if duration is None else duration / max(last, 1)
        steps = min(int(np.ceil(last * pace - 1e-9)) + c.hold_steps, env.max_path_length)
        obs = sim.reset_to(env, rand_vec)
        keep = set(np.linspace(0, steps, frames).round().astype(int).tolist()) if frames else set()
        images = [render_rgbd(env, self.camera_name)[0]] if 0 in keep else []
        success_step, info, tracking = None, {}, 0.0
        for k in range(steps):
            target = _at(positions, (k + 1) / pace)
            xyz = np.clip((target - sim.mocap_pos(env)) / env.action_scale, -1.0, 1.0)
            grip = motion_lib.g_to_gripper_command(_at(g, k / pace))
            obs, _, _, _, info = env.step(np.append(xyz, grip).astype(np.float32))
            tracking += float(np.linalg.norm(target - sim.mocap_pos(env)))
            if success_step is None and info["success"] >= 1:
                success_step = k + 1
            if k + 1 in keep:
                images.append(render_rgbd(env, self.camera_name)[0])
        return self._result(obs, info, success_step, steps, tracking, images)


def _at(values: np.ndarray, tau):
    """Per-waypoint values (T,) or (T, D) at waypoint time tau (a number or an array), linearly interpolated
    and clamped to the motion's span."""
    grid = np.arange(len(values), dtype=np.float64)
    tau = np.clip(tau, 0.0, len(values) - 1)
    if values.ndim == 1:
        return np.interp(tau, grid, values)
    return np.stack([np.interp(tau, grid, values[:, a]) for a in range(values.shape[1])], axis=-1)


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
