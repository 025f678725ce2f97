"""The generated URDF against the DH model: pybullet link poses vs the PowerCube model's fk."""
import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hal.sim.scene import SimScene
from hal.sim.urdf import generate_urdf
from rigmodel import load_arm
from rigmodel.arm import from_dh
from rigmodel.frames import DEFAULT_HAND_EYE
from rigmodel.kinematics import TABLE_I_ALPHA, JointLimits
from vservo import cli
from vservo.paths import URDF_FILE


def _random_q(arm, rng, n):
    return rng.uniform(arm.limits.lower, arm.limits.upper, size=(n, 7))


@pytest.fixture(scope="module")
def scene():
    with SimScene() as s:
        yield s


def test_committed_urdf_is_the_generated_one():
    assert URDF_FILE.read_text() == generate_urdf()


def test_urdf_joints_carry_the_dh_limits():
    limits = JointLimits()
    root = ET.fromstring(generate_urdf())
    joints = [j for j in root.findall("joint") if j.get("type") == "revolute"]
    assert [j.get("name") for j in joints] == [f"joint{i}" for i in range(1, 8)]
    lo = [float(j.find("limit").get("lower")) for j in joints]
    hi = [float(j.find("limit").get("upper")) for j in joints]
    vel = [float(j.find("limit").get("velocity")) for j in joints]
    np.testing.assert_array_equal(lo, limits.lower)
    np.testing.assert_array_equal(hi, limits.upper)
    np.testing.assert_array_equal(vel, limits.max_velocity)
    assert [link.get("name") for link in root.findall("link")][-2:] == ["flange", "camera"]


def test_flange_and_camera_poses_match_forward_kinematics(scene):
    arm = load_arm("powercube")
    for q in _random_q(arm, np.random.default_rng(1), 100):
        scene.set_configuration(q)
        T = arm.fk(q)
        np.testing.assert_allclose(scene.flange_pose(), T, atol=1e-6, rtol=0)
        np.testing.assert_allclose(scene.camera_pose(), T @ DEFAULT_HAND_EYE, atol=1e-6, rtol=0)


def test_other_dh_offsets_and_hand_eye_are_honoured():
    rng = np.random.default_rng(2)
    arm = from_dh([0.3, 0.0, 0.35, 0.0, 0.3, 0.0, 0.2], np.zeros(7), TABLE_I_ALPHA, limits=JointLimits(),
                  home=load_arm("powercube").home)
    hand_eye = np.eye(4)
    hand_eye[:3, :3] = Rotation.random(random_state=3).as_matrix()
    hand_eye[:3, 3] = (0.01, -0.02, 0.07)
    with SimScene(arm=arm, hand_eye=hand_eye) as s:
        for q in _random_q(arm, rng, 20):
            s.set_configuration(q)
            np.testing.assert_allclose(s.flange_pose(), arm.fk(q), atol=1e-6, rtol=0)
            np.testing.assert_allclose(s.camera_pose(), arm.fk(q) @ hand_eye, atol=1e-6, rtol=0)


def test_reflection_as_hand_eye_is_refused():
    with pytest.raises(ValueError, match="det = \\+1"):
        generate_urdf(hand_eye=np.diag([1.0, -1.0, 1.0, 1.0]))


def test_urdf_command_writes_file(tmp_path, capsys):
    out = tmp_path / "arm.urdf"
    assert cli.main(["urdf", "--out", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result == {"robot": "powercube", "path": str(out), "links": 10, "source": None}
    assert out.read_text() == generate_urdf()
