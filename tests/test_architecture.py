"""The package layering, the backend registries, the shared checks of `hal.Robot`, and a regular
(non-editable) install that finds its data."""
import importlib.metadata
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fakes import FakeRobot

import hal
from hal.errors import LimitViolation, RobotHalted, UnknownBackend
from rigmodel.kinematics import HOME

ROOT = Path(__file__).resolve().parent.parent


def _modules_loaded_by(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys; print(' '.join(sys.modules))"],
                         capture_output=True, text=True, check=True, cwd=ROOT).stdout
    return set(out.split())


def test_hal_imports_nothing_from_vservo():
    loaded = _modules_loaded_by("import hal, hal.sim, hal.sim.trials, hal.powercube, hal.cia402, hal.cameras, "
                                "hal.opencv_camera")
    assert not {m for m in loaded if m == "vservo" or m.startswith("vservo.")}


def test_rigmodel_imports_neither_package():
    loaded = _modules_loaded_by("import rigmodel.kinematics, rigmodel.camera, rigmodel.frames")
    assert not {m for m in loaded if m.split(".")[0] in ("vservo", "hal")}


def test_the_readme_layout_names_every_vservo_module():
    """Every module of vservo's subpackages is named in the README's layout, and the layout names no module
    that is not there (the regroup by concern is documented as it is)."""
    layout = (ROOT / "README.md").read_text().split("## Layout", 1)[1].split("```")[1]
    lines = layout.splitlines()
    for package in ("vision", "resolution", "loop", "outputs"):
        start = next(i for i, text in enumerate(lines) if text.startswith(f"  {package}/"))
        end = next(i for i in range(start + 1, len(lines)) if not lines[i].startswith(" " * 15))
        line = " ".join(lines[start:end])
        modules = {p.stem for p in (ROOT / "vservo" / package).glob("*.py")} - {"__init__"}
        named = {m for m in modules if re.search(rf"\b{m}\b", line)}
        assert named == modules, (package, modules - named)


def test_move_to_checks_before_the_backend_sees_anything():
    r = FakeRobot()
    with pytest.raises(ValueError, match="joint 3 is not finite"):
        r.move_to(np.where(np.arange(7) == 2, np.nan, HOME), 0.1)
    with pytest.raises(LimitViolation, match="joint 2: position"):
        r.move_to(HOME + np.eye(7)[1] * 3.0, 10.0)
    with pytest.raises(LimitViolation, match="step velocity"):
        r.move_to(HOME + 0.3, 0.1)  # 3 rad/s against 1.05 rad/s
    with pytest.raises(ValueError, match="duration"):
        r.move_to(HOME, 0.0)
    assert r.sent == []
    r.move_to(HOME + 0.05, 0.1)
    r.move_to(HOME + 0.15, 0.1)  # starts where the first step ends: 1 rad/s, allowed
    with pytest.raises(LimitViolation, match="step velocity"):
        r.move_to(HOME + 0.3, 0.1)  # 1.5 rad/s from the last target
    assert len(r.sent) == 2 and r.velocities == []


def test_the_checks_name_the_models_joints_and_hold_its_acceleration_limit():
    """A Panda: errors name its joints; a step from rest, and a step after the one just sent, are held within
    its acceleration limit (joint 7: 20 rad/s²); a point move takes the time that limit needs; a robot that is
    not realtime (its steps run in its own time) has no stream to check."""
    from rigmodel import load_arm
    panda = load_arm("panda")
    r, home = FakeRobot(arm=panda), panda.home
    assert r.joint_names == panda.joint_names and r.n_joints == 7
    with pytest.raises(ValueError, match=r"joint 3 \(panda_joint3\) is not finite"):
        r.move_to(np.where(np.arange(7) == 2, np.nan, home), 0.1)
    with pytest.raises(LimitViolation, match=r"joint 6 \(panda_joint6\): position -0.1 outside \[-0.0175, 3.7525\]"):
        r.move_to(np.where(np.arange(7) == 5, -0.1, home), 10.0)
    joint7 = np.eye(7)[6]
    with pytest.raises(LimitViolation, match=r"joint 7 \(panda_joint7\): step acceleration 21 outside \[-20"):
        r.move_to(home + 0.21 * joint7, 0.1)                       # 2.1 rad/s from rest in 0.1 s
    r.move_to(home + 0.15 * joint7, 0.1)                            # 1.5 rad/s: 15 rad/s²
    r.move_to(home + 0.40 * joint7, 0.1)                            # 2.5 rad/s after 1.5: 10 rad/s²
    with pytest.raises(LimitViolation, match=r"joint 7 \(panda_joint7\): step acceleration -25"):
        r.move_to(home + 0.40 * joint7, 0.1)                        # a stop from 2.5 rad/s in 0.1 s
    r.point_move(home + 0.01 * joint7, speed=1.0)                   # from rest: T = √(Δq/a) ≥ 10 ms
    assert r.sent[-1][2] == pytest.approx(np.sqrt(0.01 / 20.0))    # the FakeRobot stands at home
    slow = FakeRobot(arm=panda)
    slow.realtime = False
    slow.move_to(home + 0.21 * joint7, 0.1)
    assert len(r.sent) == 3 and len(slow.sent) == 1


def test_a_halted_robot_refuses_motion_until_reset():
    r = FakeRobot()
    r.halt()
    assert r.halts == 1 and r.halted == "halt() was called"
    for attempt in (lambda: r.move_to(HOME, 1.0), lambda: r.set_velocities(np.zeros(7)), r.home):
        with pytest.raises(RobotHalted, match="halt\\(\\) was called"):
            attempt()
    r.reset()
    r.move_to(HOME, 1.0)
    assert r.halted is None and len(r.sent) == 1


def test_a_latched_fault_names_its_cause():
    r = FakeRobot()
    r._latch("module 3 reported ERROR")
    r._latch("a later fault")
    with pytest.raises(RobotHalted, match="module 3 reported ERROR"):
        r.move_to(HOME, 1.0)


def test_backends_come_from_the_registry_and_entry_points(monkeypatch):
    ep = importlib.metadata.EntryPoint("recording", "fakes:FakeRobot", hal.ENTRY_POINT_GROUP)
    real = importlib.metadata.entry_points
    monkeypatch.setattr(importlib.metadata, "entry_points",
                        lambda group=None: [ep] if group == hal.ENTRY_POINT_GROUP else real(group=group))
    assert {"sim", "powercube", "recording"} <= set(hal.backend_names())
    assert isinstance(hal.open_robot("recording"), FakeRobot)
    with pytest.raises(UnknownBackend, match="unknown robot backend 'nope'; known: .*powercube"):
        hal.open_robot("nope")


def test_a_regular_install_finds_its_data(tmp_path):
    """`pip install .` (not -e): critics, URDF and sequences come with the package."""
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--target", str(target), str(ROOT)], check=True, capture_output=True)
    env = {**os.environ, "PYTHONPATH": str(target)}
    code = ("import vservo.paths as p, vservo.resolution.resolver as r; "
            "print(p.DATA_DIR, r.CriticResolver.default() is not None, len(list(p.IMAGES_DIR.glob('*/*.png'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env,
                         cwd=tmp_path).stdout.split()
    assert out[0].startswith(str(target)) and out[1] == "True" and int(out[2]) > 50
