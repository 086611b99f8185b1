"""Meta-World v3 scenes: building a task's environment, drawing seeded start states and rebuilding them.

A start state is fully determined by the task name and the env's `rand_vec` (object and goal positions):
`reset()` with a frozen `rand_vec` is deterministic. New start states come from Meta-World's own sampler
(`seeded_rand_vec`, the env's `np_random` seeded with the episode seed), which also applies each task's
rejection rules (e.g. goal not too close to the object); the accepted vector is read back from
`_last_rand_vec` and the episode then starts from the frozen rebuild of that vector, so a stored episode
and its rebuild are the same scene by construction.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np



def _metaworld():
    import metaworld  # noqa: F401  (registers the environments)

    return metaworld


@lru_cache(maxsize=1)
def task_classes() -> dict:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    _metaworld()
    return dict(ALL_V3_ENVIRONMENTS)


@lru_cache(maxsize=1)
def policy_table() -> dict[str, type]:
    """Every Meta-World v3 task name -> its scripted policy class, matched by name.

    A policy `Sawyer<Name>V3Policy` belongs to the task whose hyphen-less name is `<name>v3`, or else to the
    task whose env class is `Sawyer<Name>EnvV3` (the two conventions Meta-World uses).
    """
    import metaworld.policies as policies

    by_key = {
        name.lower().removeprefix("sawyer").removesuffix("policy"): getattr(policies, name)
        for name in dir(policies)
        if name.startswith("Sawyer") and name.endswith("Policy")
    }
    table = {}
    for task, cls in task_classes().items():
        for key in (task.replace("-", ""), cls.__name__.lower().removeprefix("sawyer").replace("envv3", "v3")):
            if key in by_key:
                table[task] = by_key[key]
                break
    return table


def check_task(task: str) -> None:
    if task not in task_classes():
        raise ValueError(f"unknown Meta-World v3 task {task!r}; known tasks: {', '.join(sorted(task_classes()))}")
    if task not in policy_table():
        raise ValueError(f"task {task!r} has no scripted policy in metaworld.policies")


def make_env(task: str, camera_name: str | None = None, image_size: int = 256):
    """The task's env with the goal observable (the scripted policies read it), rendering from camera_name."""
    check_task(task)
    cls = task_classes()[task]
    kwargs = {}
    if camera_name is not None:
        kwargs = dict(render_mode="rgb_array", camera_name=camera_name, width=image_size, height=image_size)
    env = cls(**kwargs)
    placeholder = np.zeros(env._random_reset_space.low.shape)
    env.set_task(_metaworld()._encode_task(task, dict(rand_vec=placeholder, env_cls=cls, partially_observable=False)))
    return env


def sample_rand_vec(env, seed: int) -> np.ndarray:
    """Meta-World's own seeded draw of a start state (with the task's rejection rules) -> its rand_vec."""
    env.seed(int(seed))
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    try:
        env.reset()
    finally:
        env._freeze_rand_vec = True
    return np.array(env._last_rand_vec, dtype=np.float64)


def reset_to(env, rand_vec: np.ndarray):
    """Rebuild the start state given by rand_vec; returns the first observation."""
    env._freeze_rand_vec = True
    env._last_rand_vec = np.array(rand_vec, dtype=np.float64)
    obs, _ = env.reset()
    return obs


def hand_pos(env) -> np.ndarray:
    return np.array(env.data.body("hand").xpos, dtype=np.float64)


def mocap_pos(env) -> np.ndarray:
    """The commanded hand position: the mocap body the actions move (at most action_scale a step) and the
    hand is welded to."""
    return np.array(env.data.mocap_pos[0], dtype=np.float64)


def hand_rotation(env) -> np.ndarray:
    return np.array(env.data.body("hand").xmat, dtype=np.float64).reshape(3, 3)


def goal_pos(env) -> np.ndarray:
    return np.array(env._target_pos, dtype=np.float64)


def object_pos(obs: np.ndarray) -> np.ndarray:
    """The first object's position as the observation reports it (obs[4:7])."""
    return np.array(obs[4:7], dtype=np.float64)
