"""Figures of reports/paper.md, in the style of the paper's Fig. 2-7 (matplotlib, written as PNG)."""

from __future__ import annotations

import numpy as np

from planner.scenario import Scenario

DPI = 90


def _circle(ax, c, r, **kw):
    import matplotlib.pyplot as plt

    ax.add_patch(plt.Circle(c, r, fill=False, **kw))


def fig_paths_2d(path, sc: Scenario, gt: np.ndarray, preds: dict[str, np.ndarray], title: str) -> None:
    import matplotlib.pyplot as plt

    cols = len(preds) + 1
    fig, axes = plt.subplots(1, cols, figsize=(4 * cols, 4), squeeze=False)
    for ax, (name, st) in zip(axes[0], [("ground truth (refiner)", gt), *preds.items()], strict=True):
        for i in range(sc.n_agents):
            ax.plot(st[i, :, 0], st[i, :, 1], "o-", color="tab:blue", ms=3, lw=1)
            ax.quiver(st[i, :, 0], st[i, :, 1], st[i, :, 2], st[i, :, 3], color="tab:gray", width=0.003,
                      angles="xy", scale_units="xy", scale=2)
            ax.text(*st[i, 0, :2], "S", color="green", fontsize=8)
            ax.text(*st[i, -1, :2], "F", color="red", fontsize=8)
            if sc.n_agents > 1:
                for t in (0, sc.horizon // 2, sc.horizon):
                    _circle(ax, st[i, t, :2], sc.agent_separation / 2, color="tab:red", lw=0.5, alpha=0.5)
        for c, r, need in zip(sc.obstacle_centers, sc.obstacle_radii, sc.obstacle_separation, strict=True):
            _circle(ax, c, r, color="red", lw=1.5)
            _circle(ax, c, need - sc.agent_radius, color="red", lw=0.8, ls="--")
        ax.set_aspect("equal")
        ax.set_title(name, fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig_paths_3d(path, sc: Scenario, gt: np.ndarray, preds: dict[str, np.ndarray], title: str) -> None:
    """PRO transfers stay in the x-y plane (z = 0 throughout), so they are drawn there, the chief at the origin."""
    import matplotlib.pyplot as plt

    cols = len(preds)
    fig, axes = plt.subplots(1, cols, figsize=(4.5 * cols, 4.5), squeeze=False)
    for ax, (name, st) in zip(axes[0], preds.items(), strict=True):
        for i in range(sc.n_agents):
            ax.plot(gt[i, :, 1], gt[i, :, 0], color="black", lw=1, label="ground truth" if i == 0 else None)
            ax.plot(st[i, :, 1], st[i, :, 0], color="tab:orange", lw=1, ls="--", label=name if i == 0 else None)
            ax.plot(gt[i, 0, 1], gt[i, 0, 0], "o", color="green", ms=4)
            ax.plot(gt[i, -1, 1], gt[i, -1, 0], "s", color="red", ms=4)
        ax.plot(0, 0, "*", color="blue", ms=10, label="chief")
        ax.set_xlabel("y, along-track (m)")
        ax.set_ylabel("x, radial (m)")
        ax.set_aspect("equal")
        ax.legend(fontsize=7)
        ax.set_title(f"{name} (start o, finish s; z = 0)", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig_fuel_sizes(path, sizes: list[tuple[str, np.ndarray]], gt: np.ndarray) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    labels = ["ground truth"] + [s for s, _ in sizes]
    vals = [gt] + [f for _, f in sizes]
    ax.bar(labels, [v.mean() for v in vals], yerr=[v.std() for v in vals], color=["gray"] + ["tab:blue"] * len(sizes),
           capsize=4)
    ax.set_ylabel("fuel (sum |u| dt), mean ± std")
    ax.set_title("di2d-10: network fuel vs training data size (cf. paper Fig. 5)")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig_sweep(path, sweep: dict) -> None:
    import matplotlib.pyplot as plt

    pts = sweep["points"]
    depths = sorted({p["depth"] for p in pts})
    widths = sorted({p["width"] for p in pts})
    grid = np.full((len(depths), len(widths)), np.nan)
    for p in pts:
        grid[depths.index(p["depth"]), widths.index(p["width"])] = p["val_mse"]
    fig, ax = plt.subplots(figsize=(6, 4))
    for i, d in enumerate(depths):
        ax.plot(widths, grid[i], "o-", label=f"{d} layers")
    ax.set_yscale("log")
    ax.set_xlabel("units per layer")
    ax.set_ylabel("validation MSE (standardized)")
    ax.set_title(f"{sweep['family']}: architecture sweep (cf. paper Fig. 2)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
