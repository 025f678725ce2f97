"""The figure people expect from a servo run (as ViSP's demos draw it), from its `IterationRecord`s.

Four panels: (1) the image-plane trajectory of the centroid and of the 4 corners, from the start
(○) to the desired positions (×), in pixels with the image's extent; each frame's corners are
matched to the previous frame's (the cyclic shift nearest them), so every track follows one
physical corner; (2) the moment errors |Δx_g, Δy_g| (px), |Δa|/a* (%), |Δα| (°) per iteration
on a log scale; (3) the feature set's own errors |s_i − s*_i| (log); (4) the camera pose error
(position mm, rotation °, and tilt ° when given) per iteration, log scale, or without ground truth
the commanded camera twist.  Lost frames leave gaps.
"""
from __future__ import annotations

import numpy as np

from rigmodel.camera import CameraIntrinsics
from vservo.features import Features
from vservo.plots import plt, save_figure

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
    """Write the run's figure (module docstring) to `path` (PNG).

    records: the run's `IterationRecord`s; desired: s* (`pipeline.law.desired`); pose_errors: None or
    one row per record (position mm, rotation deg[, tilt deg]); feature_names: labels of the records'
    `feature_error` entries (`pipeline.law.features.names`)."""
    if not records:
        raise ValueError("plot_servo_run: no records to plot")
    k = np.arange(len(records))
    fig, ax = plt.subplots(2, 2, figsize=(12, 9))
    axes = ax.ravel()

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

    a = axes[2]
    fe = [r.feature_error for r in records]
    if all(e is not None for e in fe):
        fe = np.abs(np.array(fe, float))
        names = feature_names or [f"s{i + 1}" for i in range(fe.shape[1])]
        for i in range(fe.shape[1]):
            a.semilogy(k, np.maximum(fe[:, i], _TINY), label=names[i])
    else:
        a.plot([], [], " ", label="no feature errors recorded")
    a.set(xlabel="iteration", title="feature errors |s − s*|")

    a = axes[3]
    if pose_errors is not None:
        pe = np.asarray(pose_errors, float)
        if pe.ndim != 2 or pe.shape[0] != len(records) or pe.shape[1] < 2:
            raise ValueError(f"plot_servo_run: pose_errors must have one row (mm, deg[, deg]) per record, "
                             f"got shape {pe.shape} for {len(records)} records")
        for i, name in enumerate(("position (mm)", "rotation (°)", "tilt (°)")[:pe.shape[1]]):
            a.semilogy(k, np.maximum(pe[:, i], _TINY), label=name)
        a.axhline(1.0, color="grey", ls=":", lw=0.8)
        a.axhline(0.5, color="grey", ls="--", lw=0.8)
        a.set(xlabel="iteration", title="camera pose error (1 mm, 0.5°)")
    else:
        v = np.array([r.v_c for r in records])
        for i, name in enumerate(("v_x", "v_y", "v_z", "ω_x", "ω_y", "ω_z")):
            a.plot(k, v[:, i], label=name)
        a.set(xlabel="iteration", title="camera twist v_c (m/s, rad/s)")
    save_figure(fig, axes, path)
