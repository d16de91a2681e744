"""Pictures of the world for notebooks and reports: views, animations, dataset statistics.

    fig = show_views(world.render())                  # RGB | depth | segmentation
    anim = animate([ep_robot, ep_human], ["robot", "human"])   # matplotlib FuncAnimation
    HTML(anim.to_jshtml())                            # inline in Jupyter
    stats = dataset_stats(ensure_datasets())          # rows: dataset, task, embodiment, kept, failed, frames
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..datasets.episode import MANIFEST


def show_views(obs: dict, title: str = ""):
    """One figure: the RGB image, the depth (m) and the body segmentation."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(11, 3.6))
    axes[0].imshow(obs["rgb"])
    axes[0].set_title(f"RGB {title}".strip())
    im = axes[1].imshow(obs["depth"], cmap="viridis", vmax=np.percentile(obs["depth"], 99))
    fig.colorbar(im, ax=axes[1], fraction=0.046, label="depth (m)")
    axes[1].set_title("depth")
    seg = obs["seg_body"].astype(float)
    seg[seg < 0] = np.nan
    axes[2].imshow(seg, cmap="tab20", interpolation="nearest")
    axes[2].set_title("segmentation (body id)")
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    return fig


def animate(episodes: list, titles: list[str], every: int = 1, interval_ms: int = 200):
    """A matplotlib animation playing the episodes' RGB frames side by side (shorter ones hold their last frame)."""
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation

    if len(episodes) != len(titles):
        raise ValueError(f"need one title per episode, got {len(episodes)} episodes and {len(titles)} titles")
    T = max(ep.T for ep in episodes)
    fig, axes = plt.subplots(1, len(episodes), figsize=(3.4 * len(episodes), 3.6), squeeze=False)
    images = []
    for ax, ep, title in zip(axes[0], episodes, titles):
        images.append(ax.imshow(ep.rgb[0]))
        ax.set_title(f"{title}\n{ep.instruction}", fontsize=9)
        ax.axis("off")
    fig.tight_layout()

    def frame(t):
        for im, ep in zip(images, episodes):
            im.set_data(ep.rgb[min(t, ep.T - 1)])
        return images

    anim = FuncAnimation(fig, frame, frames=range(0, T, every), interval=interval_ms * every, blit=True)
    plt.close(fig)
    return anim


def dataset_stats(folder: str | Path) -> list[dict]:
    """Per dataset and task: kept and failed episodes, success rate, frames, megabytes."""
    rows = []
    for sub in sorted(Path(folder).iterdir()):
        if not (sub / MANIFEST).is_file():
            continue
        data = json.loads((sub / MANIFEST).read_text())
        for task in data["config"]["tasks"]:
            kept = [r for r in data["episodes"] if r["task"] == task]
            failed = [r for r in data["failed"] if r["task"] == task]
            rows.append({"dataset": sub.name, "task": task, "embodiment": data["config"]["embodiment"],
                         "kept": len(kept), "failed": len(failed),
                         "success": len(kept) / max(1, len(kept) + len(failed)),
                         "frames": sum(r["T"] for r in kept), "MB": sum(r["bytes"] for r in kept + failed) / 1e6})
    if not rows:
        raise FileNotFoundError(f"no dataset manifests under {folder} (run `python -m minimotovla generate`)")
    return rows
