"""A dataset episode's first frame with its motion drawn on it: colour by time, gripper closures marked."""

from __future__ import annotations

import numpy as np

from r2diff.data.storage import open_dataset
from r2diff.motion_state import GRIP, U, UV, V


def overlay(path: str, split: str, index: int, out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open_dataset(path) as f:
        n = f[split]["seed"].shape[0]
        if not 0 <= index < n:
            raise ValueError(f"index {index} is outside {split} (0..{n - 1})")
        rgb = f[split]["rgb"][index]
        motion = f[split]["motion"][index]
        seed = int(f[split]["seed"][index])
        task = f.attrs["task"]
    size = rgb.shape[0]
    fig, ax = plt.subplots(figsize=(5, 5), dpi=max(100, size // 5 * 2))
    ax.imshow(rgb, extent=(-0.5, size - 0.5, size - 0.5, -0.5))
    time = np.linspace(0, 1, len(motion))
    ax.plot(motion[:, U], motion[:, V], color="white", linewidth=0.8, alpha=0.6)
    # Rings behind the time-coloured dots, so that both stay visible.
    closed = motion[:, GRIP] < 0.5
    ax.scatter(motion[closed, U], motion[closed, V], facecolors="none", edgecolors="red", s=70, linewidths=0.8,
               zorder=3, label="gripper closed (g < 0.5)")
    points = ax.scatter(motion[:, U], motion[:, V], c=time, cmap="viridis", s=12, zorder=4)
    ax.scatter(*motion[0, UV], marker="s", color="white", edgecolors="black", s=50, zorder=5, label="start")
    ax.set_xlim(-0.5, size - 0.5)
    ax.set_ylim(size - 0.5, -0.5)
    ax.set_title(f"{task} {split}[{index}] seed {seed}")
    ax.legend(loc="lower left", fontsize=7)
    fig.colorbar(points, ax=ax, fraction=0.046, pad=0.04, label="time (0 = start, 1 = end)")
    ax.set_axis_off()
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
