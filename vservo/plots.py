"""Figures for the positioning runs (matplotlib, headless Agg backend)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def save_figure(fig, axes, path) -> None:
    """Grid and legend on each 2-D axis, tight layout, write the PNG, free the figure."""
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_reach(run, goal, path, title: str = "") -> None:
    """The paper's Figs. 2–3: flange path, error, Δθ and θ per step."""
    fig = plt.figure(figsize=(11, 8))
    ax = fig.add_subplot(2, 2, 1, projection="3d")
    ax.plot(*run.x.T, "o-", label="flange")
    ax.scatter(*goal, color="red", marker="*", s=120, label="goal")
    ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_zlabel("z (m)"), ax.legend()
    ax = fig.add_subplot(2, 2, 2)
    ax.semilogy(np.maximum(run.error * 1e3, 1e-12), "o-")
    ax.axhline(0.5, color="grey", ls="--", label="0.5 mm")
    ax.set_xlabel("step"), ax.set_ylabel("‖e‖ (mm)"), ax.legend()
    ax = fig.add_subplot(2, 2, 3)
    ax.plot(np.arange(1, len(run.dq) + 1), run.dq, "o-")
    ax.set_xlabel("step"), ax.set_ylabel("Δθ (rad)"), ax.legend([f"θ{i + 1}" for i in range(7)], fontsize=7)
    ax = fig.add_subplot(2, 2, 4)
    ax.plot(run.q, "o-")
    ax.set_xlabel("step"), ax.set_ylabel("θ (rad)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
