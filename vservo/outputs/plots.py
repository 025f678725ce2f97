"""Figures for the positioning runs (matplotlib, headless Agg backend).

A servo or replay figure shows every feature of the set in use, by the set's own names, one axis
per unit (`FEATURE_UNITS`, never two units on one axis): normalized image coordinates (x_g, y_g,
the corners x_i, y_i), the normalized moments in metres (x_n = a_n x_g, y_n = a_n y_g and
a_n = Z*·sqrt(a*/a), Tahri & Chaumette), the area a (normalized units²), the dimensionless tilt
invariants s_x, s_y, and angles (α) in degrees.  Velocities are split the same way: linear m/s,
angular deg/s (camera twist), joint velocities deg/s.  Lost frames (NaN) leave gaps.
"""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

#: unit key → (what the axis shows, the unit in its label, the factor from the feature's own unit)
UNITS = {"coordinate": ("image coordinates", "normalized", 1.0),
         "metre": ("normalized moments", "m", 1.0),
         "area": ("area", "normalized units²", 1.0),
         "ratio": ("tilt invariants", "dimensionless", 1.0),
         "angle": ("orientation", "°", 180.0 / math.pi),
         "other": ("other features", "own units", 1.0)}
#: feature name (`vservo.vision.visual_features` sets) → unit key; a name not listed is "other"
FEATURE_UNITS = {"x_g": "coordinate", "y_g": "coordinate",
                 **{f"{c}_{i}": "coordinate" for i in range(1, 5) for c in ("x", "y")},
                 "x_n": "metre", "y_n": "metre", "a_n": "metre", "a": "area",
                 "s_x": "ratio", "s_y": "ratio", "alpha": "angle"}
TWIST_NAMES = ("v_x", "v_y", "v_z", "ω_x", "ω_y", "ω_z")


def unit_groups(names) -> list[tuple[str, list[int]]]:
    """[(unit key, indices into `names`)], one per unit, in the order the units first appear."""
    groups: dict[str, list[int]] = {}
    for i, name in enumerate(names):
        groups.setdefault(FEATURE_UNITS.get(name, "other"), []).append(i)
    return list(groups.items())


def feature_error_array(rows, n: int) -> np.ndarray:
    """(len(rows), n) float array of per-frame error vectors; None (a lost frame, or none recorded) → NaN."""
    out = np.full((len(rows), n), np.nan)
    for k, e in enumerate(rows):
        if e is not None:
            out[k] = [np.nan if v is None else v for v in e]
    return out


def plot_feature_errors(axes, k, errors: np.ndarray, names, xlabel: str) -> None:
    """On `axes` (one per `unit_groups(names)`), each feature's error e_i = s_i − s*_i in its unit."""
    for ax, (unit, idx) in zip(axes, unit_groups(names), strict=True):
        what, label, scale = UNITS[unit]
        for i in idx:
            ax.plot(k, errors[:, i] * scale, label=names[i])
        ax.set(xlabel=xlabel, ylabel=f"s − s* ({label})", title=f"feature errors: {what}")


def plot_twist(ax_linear, ax_angular, k, v: np.ndarray, xlabel: str, title: str = "camera velocity v_c") -> None:
    """The 6 components of a twist (N, 6) [v (m/s), ω (rad/s)]: linear in m/s, angular in deg/s."""
    for i in range(3):
        ax_linear.plot(k, v[:, i], label=TWIST_NAMES[i])
        ax_angular.plot(k, np.degrees(v[:, 3 + i]), label=TWIST_NAMES[3 + i])
    ax_linear.set(xlabel=xlabel, ylabel="m/s", title=f"{title}: linear")
    ax_angular.set(xlabel=xlabel, ylabel="°/s", title=f"{title}: angular")


def stacked_axes(n: int, width: float = 9.0, height: float = 2.3):
    """(figure, n axes stacked vertically, sharing the x axis; `bottom_xlabel` once they are drawn)."""
    fig, ax = plt.subplots(n, 1, figsize=(width, height * n), sharex=True, squeeze=False)
    return fig, list(ax[:, 0])


def bottom_xlabel(axes) -> None:
    """Axes sharing x: its label only under the last one."""
    for ax in axes[:-1]:
        ax.set_xlabel("")


def run_figure(records, feature_names, dt: float):
    """(figure, axes) of one servo run: the feature set's errors per iteration (one axis per unit,
    `plot_feature_errors`), then the joint velocities Δθ/dt in deg/s (zero where no step was made)."""
    if not records:
        raise ValueError("run_figure: no records to plot")
    names = tuple(feature_names)
    k = np.arange(len(records))
    errors = feature_error_array([r.feature_error for r in records], len(names))
    joints = next((len(r.dq) for r in records if r.dq is not None), 0)
    qd = np.array([r.dq / dt if r.dq is not None else np.zeros(joints) for r in records])
    groups = unit_groups(names)
    fig, axes = stacked_axes(len(groups) + 1)
    plot_feature_errors(axes[:-1], k, errors, names, "iteration")
    for j in range(qd.shape[1]):
        axes[-1].plot(k, np.degrees(qd[:, j]), label=f"θ{j + 1}")
    axes[-1].set(xlabel="iteration", ylabel="°/s", title="joint velocities Δθ/dt")
    bottom_xlabel(axes)
    return fig, axes


def plot_run(records, feature_names, dt: float, path) -> None:
    """`run_figure` written to `path` (`save_figure`): the paper's Figs. 6–7 for every feature of the set."""
    fig, axes = run_figure(records, feature_names, dt)
    save_figure(fig, axes, path)


def save_figure(fig, axes, path) -> None:
    """Grid and legend on each axis of `axes`, tight layout, write `path` in the format its suffix names
    (PNG without one: nothing is appended to the name), free the figure.  OSError naming `path` when
    it cannot be written."""
    try:
        for ax in axes:
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8)
        fig.tight_layout()
        try:
            fig.savefig(path, dpi=100, format=Path(path).suffix[1:].lower() or "png")
        except OSError as exc:
            raise OSError(f"{path}: could not write the figure ({exc.strerror or exc})") from exc
    finally:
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
    ax.set_xlabel("step"), ax.set_ylabel("Δθ (rad)"), ax.legend([f"θ{i + 1}" for i in range(np.shape(run.dq)[1])], fontsize=7)
    ax = fig.add_subplot(2, 2, 4)
    ax.plot(run.q, "o-")
    ax.set_xlabel("step"), ax.set_ylabel("θ (rad)")
    fig.suptitle(title)
    save_figure(fig, [], path)
