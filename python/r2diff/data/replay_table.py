"""Which Meta-World tasks the system can do at all (`r2diff replay-table`).

For every task with a scripted policy: collect a small dataset, replay its test split open-loop with the
executor, and tabulate expert yield, replay success, final distance and tracking error. Each finished task
leaves RECORDS/<task>.json with the settings that decide its numbers; a rerun with the same settings takes
it from there (resumable), a rerun with other settings replays again. Tasks run two at a time by default,
each in its own process (one simulator per process).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path


def all_tasks() -> list[str]:
    """Every Meta-World v3 task that has a scripted policy, in name order."""
    from r2diff.data import sim

    return sorted(set(sim.task_classes()) & set(sim.policy_table()))


def settings_of(args_like: dict, controller) -> dict:
    keys = ("train", "test", "image_size", "seed_base", "camera", "motion_length", "motion_point")
    return {**{k: args_like[k] for k in keys}, "controller": asdict(controller)}


def run_task(task: str, data_dir: str, records: str, settings: dict) -> dict:
    """Collect (or resume collecting) the task's small dataset, replay its test split, write its record."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import h5py

    from r2diff.data.collect import collect
    from r2diff.data.executor import Controller
    from r2diff.data.replay import replay

    record_path = Path(records) / f"{task}.json"
    if record_path.exists():
        saved = json.loads(record_path.read_text())
        if saved.get("settings") == settings:
            return dict(saved, restored=True)
    data = Path(data_dir) / f"{task}.h5"
    start = time.perf_counter()
    if not data.exists():
        partial = data.with_name(data.name + ".partial")
        collect(task, str(data), train=settings["train"], test=settings["test"], image_size=settings["image_size"],
                camera_name=settings["camera"], motion_length=settings["motion_length"], seed_base=settings["seed_base"],
                resume=partial.exists(), progress=False, motion_point=settings["motion_point"])
    with h5py.File(data, "r") as f:
        collection = json.loads(f.attrs["collection"])
        if (collection["train"], collection["test"], collection["image_size"], collection["seed_base"],
                collection.get("motion_point", "hand")) != (settings["train"], settings["test"], settings["image_size"],
                                                            settings["seed_base"], settings["motion_point"]):
            raise ValueError(f"{data} was collected with other settings ({collection}); use another --data-dir")
        kept = {s: int(f[s]["seed"].shape[0]) for s in ("train", "test")}
        failures = {s: len(json.loads(f[s].attrs["failed_seeds"])) for s in ("train", "test")}
    result = replay(str(data), "test", controller=Controller(**settings["controller"]), progress=False)
    record = {"task": task, "settings": settings, "expert_kept": sum(kept.values()),
              "expert_attempted": sum(kept.values()) + sum(failures.values()), "replay": result,
              "wall_s": time.perf_counter() - start}
    record_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = record_path.with_name(record_path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    os.replace(tmp, record_path)
    return record


def executor_words(c: dict) -> str:
    common = f"{c['steps_per_waypoint']} step(s) a waypoint, {c['hold_steps']} hold steps"
    if c["mode"] == "commanded":
        return f"mode commanded (the mocap moved along the motion over the demo's own length), {c['hold_steps']} hold steps"
    if c["mode"] == "hand":
        return f"mode hand, kp {c['kp']}, feed-forward {'on' if c['feedforward'] else 'off'}, {common}"
    pace = "fixed pace" if c["advance_tolerance"] is None else \
        f"pace x{c['slow_rate']} while the hand is over {1000 * c['advance_tolerance']:g} mm from its target"
    return (f"mode mocap (lag model, correction gain {c['correction_gain']}, integral {c['integral_gain']} a step "
            f"clamped to {1000 * c['offset_limit']:g} mm), {pace}, {common}")


def markdown(rows: list[dict], settings: dict, command: str, missing: list[str]) -> str:
    modes = {r["replay"].get("mode", settings["controller"]["mode"]) for r in rows}
    c = dict(settings["controller"], mode=modes.pop() if len(modes) == 1 else settings["controller"]["mode"])
    ok = [r for r in rows if r["replay"]["success_rate"] >= 0.95]
    lines = [
        "# Open-loop replay of every Meta-World v3 task",
        "",
        f"Each task: {settings['train']} train + {settings['test']} test episodes of its scripted policy "
        f"(seed base {settings['seed_base']}, camera {settings['camera']}, {settings['image_size']} px, T = "
        f"{settings['motion_length']}, motion following the {settings.get('motion_point', 'hand')}); the test split's stored motions replayed by the executor: {executor_words(c)} "
        "(docs/data.md). Written by:",
        "",
        "```bash",
        command,
        "```",
        "",
        f"**{len(ok)} of {len(rows)} tasks replay at >= 95 %.**" + (f" Not finished: {', '.join(missing)}." if missing else ""),
        "",
        "| task | expert kept / attempted | replay success (test) | mean final obj_to_target (m) | mean tracking error (mm) |",
        "|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: r["task"]):
        p = r["replay"]
        lines.append(f"| {r['task']} | {r['expert_kept']} / {r['expert_attempted']} | {p['success_rate']:.0%} of {p['episodes']} "
                     f"| {p['mean_final_distance']:.3f} | {1000 * p['mean_tracking_error']:.1f} |")
    return "\n".join(lines) + "\n"
