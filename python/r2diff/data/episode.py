"""One expert demonstration: a seeded start state, the scripted policy run to success, what gets stored."""

from __future__ import annotations

import warnings

import numpy as np

from r2diff.data import motion as motion_lib
from r2diff.data import sim, storage
from r2diff.data.camera import Camera, render_rgbd

# The scripted policies warn on every call that their gains exceed the action range the env clips to.
warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)


def run_expert(env, task: str, seed: int, camera_name: str, camera: Camera, motion_length: int,
               post_success_steps: int, motion_point: str = "mocap", render_states: bool = False) -> dict:
    """Run the task's scripted policy from the start state drawn with `seed`.

    Stops `post_success_steps` steps after the first step with info["success"] == 1 (or at the task's
    horizon). Returns {"success": False, "seed": seed} when the expert never succeeded, else every stored
    field of the episode. The motion follows `motion_point`: "mocap", the position the expert commanded
    (what its actions moved), or "hand", the hand body that trails it. With `render_states` the episode also
    holds every state's RGB-D frame (`frames_rgb` (L+1, H, W, 3), `frames_depth` (L+1, H, W)) and hand rotation
    (`hand_rotation` (L+1, 3, 3)): the expert is deterministic, so a stored episode's seed renders its whole video.
    """
    if motion_point not in storage.MOTION_POINTS:
        raise ValueError(f"motion_point must be one of {storage.MOTION_POINTS}, got {motion_point!r}")
    rand_vec = sim.sample_rand_vec(env, seed)
    obs = sim.reset_to(env, rand_vec)
    episode = dict(seed=int(seed), rand_vec=rand_vec, start_qpos=env.data.qpos.copy(),
                   start_qvel=env.data.qvel.copy(), object_pos=sim.object_pos(obs), goal_pos=sim.goal_pos(env))
    episode["rgb"], episode["depth"] = render_rgbd(env, camera_name)

    policy = sim.policy_table()[task]()
    hand, tcp, rot, opening, command = [sim.hand_pos(env)], [env.tcp_center.copy()], [sim.hand_rotation(env)], \
        [obs[3]], []
    mocap = [sim.mocap_pos(env)]
    frames = [(episode["rgb"], episode["depth"])]
    success_step = None
    for step in range(env.max_path_length):
        action = np.clip(policy.get_action(obs), -1.0, 1.0)
        obs, _, _, truncated, info = env.step(action)
        command.append(action[3])
        hand.append(sim.hand_pos(env))
        mocap.append(sim.mocap_pos(env))
        tcp.append(env.tcp_center.copy())
        rot.append(sim.hand_rotation(env))
        opening.append(obs[3])
        if render_states:
            frames.append(render_rgbd(env, camera_name))
        if success_step is None and info["success"] >= 1:
            success_step = step + 1
        if truncated or (success_step is not None and step + 1 >= success_step + post_success_steps):
            break
    if success_step is None:
        return dict(success=False, seed=int(seed))
    command.append(command[-1])
    hand, mocap, rot, command = np.array(hand), np.array(mocap), np.array(rot), np.array(command, dtype=np.float64)
    episode.update(
        success=True,
        length=len(hand) - 1,
        success_step=success_step,
        hand_pos=hand,
        mocap_pos=mocap,
        tcp_pos=np.array(tcp),
        gripper_opening=np.array(opening, dtype=np.float64),
        gripper_command=command,
        motion=motion_lib.encode(camera, mocap if motion_point == "mocap" else hand, rot, command, motion_length),
    )
    if render_states:
        episode.update(frames_rgb=np.stack([f[0] for f in frames]), frames_depth=np.stack([f[1] for f in frames]),
                       hand_rotation=np.array(rot))
    return episode
