"""The figure people expect from a servo run (as ViSP's demos draw it), from its `IterationRecord`s.

Four panels: (1) the image-plane trajectory of the centroid and of the 4 corners, from the start
(○) to the desired positions (×), in pixels with the image's extent; each frame's corners are
matched to the previous frame's (the cyclic shift nearest them), so every track follows one
physical corner; (2) the moment errors |Δx_g, Δy_g| (px), |Δa|/a* (%), |Δα| (°) per iteration
on a log scale; (3) every feature of the set in use, |s_i − s*_i| by the set's names on a log
scale, one axis per unit (`vservo.outputs.plots.unit_groups`: normalized coordinates, normalized moments
in m, area, the tilt invariants, α in degrees); (4) the camera pose error (position mm, rotation °,
and tilt ° when given) per iteration, log scale, or without ground truth the commanded camera
twist, linear (m/s) and angular (°/s) on their own axes.  Lost frames leave gaps.

A long run (a moving target tracked for minutes, `vservo.loop.servo.RunTrace`) is drawn over time instead
(`plot_long_run`): each joint's margin to its nearer limit (rad; with several runs, the smallest margin of
each), the manipulability √det(J Jᵀ), the centroid error (px) and the camera's position (mm) and rotation (°)
errors to the moving desired pose, on log scales, one unit per axis.
"""
from __future__ import annotations

import numpy as np

from rigmodel.camera import CameraIntrinsics
from vservo.outputs.plots import (
    UNITS,
    bottom_xlabel,
    feature_error_array,
    plot_twist,
    plt,
    save_figure,
    stacked_axes,
    unit_groups,
)
from vservo.vision.features import Features

_TINY = 1e-12  # floor of the log-scale panels (an exact zero would vanish)


def _corner_tracks(records) -> np.ndarray:
    """(N, 4, 2) normalized corners per record, matched frame to frame; NaN where none were found."""
    tracks = np.full((len(records), 4, 2), np.nan)
    previous = None
    for k, rec in enumerate(records):
        c = rec.features.corners
        if not rec.valid or c is None:
            continue
        if previous is not None:
            c = min((np.roll(c, -s, axis=0) for s in range(4)), key=lambda x: float(np.sum((x - previous) ** 2)))
        tracks[k] = previous = c
    return tracks


def plot_servo_run(records, desired: Features, intrinsics: CameraIntrinsics, path, pose_errors=None, *,
                   feature_names=None) -> None:
    """Write the run's figure (`servo_run_figure`, module docstring) to `path` (PNG)."""
    fig, axes = servo_run_figure(records, desired, intrinsics, pose_errors, feature_names=feature_names)
    save_figure(fig, axes, path)


def servo_run_figure(records, desired: Features, intrinsics: CameraIntrinsics, pose_errors=None, *,
                     feature_names=None):
    """(figure, its axes) of a run (module docstring).

    records: the run's `IterationRecord`s; desired: s* (`pipeline.law.desired`); pose_errors: None or
    one row per record (position mm, rotation deg[, tilt deg]); feature_names: labels of the records'
    `feature_error` entries (`pipeline.law.features.names`; s1, s2, … when not given)."""
    if not records:
        raise ValueError("plot_servo_run: no records to plot")
    if pose_errors is not None:
        pose_errors = np.asarray(pose_errors, float)
        if pose_errors.ndim != 2 or pose_errors.shape[0] != len(records) or pose_errors.shape[1] < 2:
            raise ValueError(f"plot_servo_run: pose_errors must have one row (mm, deg[, deg]) per record, "
                             f"got shape {pose_errors.shape} for {len(records)} records")
    k = np.arange(len(records))
    fe = [r.feature_error for r in records]
    first = next((e for e in fe if e is not None), None)
    names = () if first is None else tuple(feature_names or (f"s{i + 1}" for i in range(len(first))))
    groups = unit_groups(names)
    fig = plt.figure(figsize=(12, 9 + 2.0 * max(len(groups) - 1, 0)))
    grid = fig.add_gridspec(2, 2, height_ratios=(1.0, 1.0 + 0.5 * max(len(groups) - 1, 0)))
    axes = [fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])]
    feature_axes = (list(grid[1, 0].subgridspec(len(groups), 1).subplots(sharex=True, squeeze=False)[:, 0])
                    if groups else [fig.add_subplot(grid[1, 0])])
    axes += feature_axes

    a = axes[0]
    xy = np.array([[r.features.xg, r.features.yg] if r.valid else [np.nan, np.nan] for r in records])
    uv = intrinsics.to_pixels(np.nan_to_num(xy))
    uv[~np.isfinite(xy).all(axis=1)] = np.nan
    a.plot(uv[:, 0], uv[:, 1], ".-", color="k", label="centroid")
    tracks = _corner_tracks(records)
    for i in range(4):
        t = tracks[:, i]
        px = np.full_like(t, np.nan)
        ok = np.isfinite(t).all(axis=1)
        if ok.any():
            px[ok] = intrinsics.to_pixels(t[ok])
        a.plot(px[:, 0], px[:, 1], ".-", ms=3, label=f"corner {i + 1}")
        if ok.any():
            a.plot(*px[np.flatnonzero(ok)[0]], "o", color="grey", mfc="none")
    d = intrinsics.to_pixels(np.array([desired.xg, desired.yg]))
    a.plot(*d, "x", color="red", ms=10, mew=2, label="desired")
    if desired.corners is not None:
        dc = intrinsics.to_pixels(desired.corners)
        a.plot(dc[:, 0], dc[:, 1], "x", color="red", ms=8, mew=2)
        a.plot(*np.vstack([dc, dc[:1]]).T, "--", color="red", lw=0.8)
    a.set(xlim=(0, intrinsics.width), ylim=(intrinsics.height, 0), aspect="equal", xlabel="u (px)",
          ylabel="v (px)", title="image-plane trajectory (○ start, × desired)")

    a = axes[1]
    err = np.array([r.error for r in records], float)
    a.semilogy(k, np.maximum(np.hypot(err[:, 0] * intrinsics.fx, err[:, 1] * intrinsics.fy), _TINY),
               label="centroid (px)")
    a.semilogy(k, np.maximum(100 * np.abs(err[:, 2]) / desired.a, _TINY), label="area (%)")
    a.semilogy(k, np.maximum(np.degrees(np.abs(err[:, 3])), _TINY), label="α (°)")
    a.set(xlabel="iteration", title="moment errors")

    if groups:
        errors = np.abs(feature_error_array(fe, len(names)))
        for a, (unit, idx) in zip(feature_axes, groups, strict=True):
            what, label, scale = UNITS[unit]
            for i in idx:
                a.semilogy(k, np.maximum(errors[:, i] * scale, _TINY), label=names[i])
            a.set(ylabel=label, title=f"|s − s*|: {what}")
        feature_axes[-1].set_xlabel("iteration")
    else:
        feature_axes[0].plot([], [], " ", label="no feature errors recorded")
        feature_axes[0].set(xlabel="iteration", title="feature errors |s − s*|")

    if pose_errors is not None:
        a = fig.add_subplot(grid[1, 1])
        axes.append(a)
        for i, name in enumerate(("position (mm)", "rotation (°)", "tilt (°)")[:pose_errors.shape[1]]):
            a.semilogy(k, np.maximum(pose_errors[:, i], _TINY), label=name)
        a.axhline(1.0, color="grey", ls=":", lw=0.8)
        a.axhline(0.5, color="grey", ls="--", lw=0.8)
        a.set(xlabel="iteration", title="camera pose error (1 mm, 0.5°)")
    else:
        twist_axes = list(grid[1, 1].subgridspec(2, 1).subplots(sharex=True)[:])
        axes += twist_axes
        plot_twist(*twist_axes, k, np.array([r.v_c for r in records]), "iteration", "camera twist v_c")
        bottom_xlabel(twist_axes)
    return fig, axes


def plot_long_run(traces, path, *, title: str = "") -> None:
    """`long_run_figure` written to `path`."""
    fig, axes = long_run_figure(traces, title=title)
    save_figure(fig, axes, path)


def long_run_figure(traces, *, title: str = ""):
    """(figure, its axes) of one long run's `RunTrace`, or of several ({label: trace}) on the same axes
    (module docstring)."""
    runs = traces if isinstance(traces, dict) else {"": traces}
    if not runs or not all(len(tr) for tr in runs.values()):
        raise ValueError("plot_long_run: no iterations to plot")
    fig, axes = stacked_axes(5, width=10.0, height=2.0)
    for label, trace in runs.items():
        a = trace.arrays()
        t, name = a["t"], f"{label}: " if label else ""
        if len(runs) == 1:
            for i in range(a["margins"].shape[1]):
                axes[0].plot(t, a["margins"][:, i], lw=0.8, label=f"θ{i + 1}")
        else:
            axes[0].plot(t, np.min(a["margins"], axis=1), lw=0.8, label=f"{label} (smallest)")
        axes[1].plot(t, a["manipulability"], lw=0.8, label=label or None)
        axes[2].semilogy(t, np.maximum(a["errors"][:, 0], _TINY), lw=0.6, label=f"{name}centroid")
        axes[3].semilogy(t, np.maximum(a["camera"][:, 0], _TINY), lw=0.6, label=f"{name}position")
        axes[4].semilogy(t, np.maximum(a["camera"][:, 1], _TINY), lw=0.6, label=f"{name}rotation")
    axes[0].set(ylabel="rad", title=f"{title + ': ' if title else ''}joint margin to the nearer limit")
    axes[1].set(ylabel="√det(J Jᵀ)", title="manipulability")
    axes[2].set(ylabel="px", title="centroid error")
    axes[3].set(ylabel="mm", title="camera position error to the moving desired pose")
    axes[4].set(ylabel="°", title="camera rotation error to the moving desired pose", xlabel="time (s)")
    bottom_xlabel(axes)
    return fig, axes
