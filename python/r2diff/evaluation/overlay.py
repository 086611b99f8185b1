"""Overlay PNGs: the first frame with the ground truth and each method's motion drawn in image space."""

from __future__ import annotations

import os


# method -> colour; the retrieved start of r2diff-ret is drawn too, dashed
COLOURS = {"r2diff-ret": "tab:red", "basic-rand": "tab:purple", "cheat-refine": "tab:orange", "dp": "tab:brown",
           "vinn": "tab:pink", "ste": "tab:blue"}


def save_overlay(path: str, query, outputs: dict, title: str) -> None:
    """Motions' (u, v) pixel tracks over the first frame; grasp closing is marked by a dot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 5), dpi=100)
    ax.imshow(query.rgb)
    ax.plot(query.truth[:, 0], query.truth[:, 1], color="lime", lw=2.5, label="ground truth")
    refined = outputs.get("r2diff-ret")
    if refined is not None and refined.retrieved is not None:
        ax.plot(refined.retrieved[:, 0], refined.retrieved[:, 1], "--", color="tab:cyan", lw=1.8,
                label=f"retrieved (train {refined.index})")
    for method, output in outputs.items():
        if method in COLOURS:
            ax.plot(output.motion[:, 0], output.motion[:, 1], color=COLOURS[method], lw=1.6,
                    label="refined (R2-Diff)" if method == "r2diff-ret" else method)
    ax.scatter([query.truth[0, 0]], [query.truth[0, 1]], c="white", s=20, zorder=3)
    ax.set_title(title, fontsize=9)
    ax.set_axis_off()
    ax.legend(loc="lower left", fontsize=7, framealpha=0.7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
