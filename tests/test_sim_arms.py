"""The simulator on every shipped URDF arm: pybullet's camera pose against the model's fk(q)·hand_eye,
joints mapped by name, meshes loaded, the target under the camera at home, a base link inside the file's
chain, the loader's prints kept off stdout; and a small sim servo per shipped arm through the CLI."""
import json
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from hal.sim.scene import SimScene
from rigmodel import SHIPPED_ARMS, load_arm
from rigmodel.kinematics import rotation_log
from vservo import cli

URDF_ARMS = [name for name in SHIPPED_ARMS if load_arm(name).urdf_path is not None]


@pytest.fixture(scope="module", params=URDF_ARMS)
def arm_scene(request):
    arm = load_arm(request.param)
    with SimScene(arm=arm) as scene:
        yield arm, scene


def _random_postures(arm, rng, n):
    return rng.uniform(arm.limits.lower, arm.limits.upper, size=(n, arm.n))


def test_shipped_arms_are_the_urdf_ones():
    assert set(URDF_ARMS) == {"panda", "iiwa14", "xarm6"}


def test_camera_pose_is_the_model_fk_times_the_mount(arm_scene):
    """pybullet's tip link frame times hand_eye against the model (yourdfpy's chain), on random postures."""
    arm, scene = arm_scene
    for q in _random_postures(arm, np.random.default_rng(4), 30):
        scene.set_configuration(q)
        T = arm.fk(q) @ arm.hand_eye
        C = scene.camera_pose()
        assert np.linalg.norm(C[:3, 3] - T[:3, 3]) < 1e-6
        assert np.linalg.norm(rotation_log(T[:3, :3].T @ C[:3, :3])) < 1e-6
        np.testing.assert_allclose(scene.configuration(), q, atol=1e-12)


def test_joints_are_mapped_by_name(arm_scene):
    arm, scene = arm_scene
    q = arm.home + np.linspace(-0.1, 0.1, arm.n)
    scene.set_configuration(q)
    by_name = {p.getJointInfo(scene.robot_id, j, physicsClientId=scene.client)[1].decode():
               p.getJointState(scene.robot_id, j, physicsClientId=scene.client)[0]
               for j in range(p.getNumJoints(scene.robot_id, physicsClientId=scene.client))}
    np.testing.assert_allclose([by_name[name] for name in arm.joint_names], q, atol=1e-12)
    with pytest.raises(ValueError, match=f"configuration must be {arm.n} finite angles"):
        scene.set_configuration(np.zeros(arm.n + 1))


def test_the_links_are_drawn_with_their_meshes(arm_scene):
    """Every visual of the arm is a mesh file of the URDF's folder, found (pybullet names the file it read)."""
    arm, scene = arm_scene
    visuals = p.getVisualShapeData(scene.robot_id, physicsClientId=scene.client)
    meshes = [Path(v[4].decode()) for v in visuals if v[2] == p.GEOM_MESH]
    assert len(meshes) >= arm.n and all(m.is_file() for m in meshes)
    assert all(arm.urdf_path.parent.resolve() in m.resolve().parents for m in meshes)


def test_home_looks_down_at_the_target(arm_scene):
    """At home the camera is 0.10 m above the model's target, image plane parallel (homes given to 0.01°)."""
    arm, scene = arm_scene
    scene.set_configuration(arm.home)
    np.testing.assert_array_equal(scene.target_pose(), arm.target_pose)
    T, T_d = scene.camera_pose(), scene.camera_pose_above_target(0.10)
    assert np.linalg.norm(T[:3, 3] - T_d[:3, 3]) < 1e-4
    assert np.degrees(np.linalg.norm(rotation_log(T_d[:3, :3].T @ T[:3, :3]))) < 0.02
    np.testing.assert_allclose(scene.configuration_for_camera_pose(T), arm.home, atol=1e-3)


def test_a_base_link_inside_the_chain_is_the_world_frame():
    """panda cut at panda_link1: the body is placed so that that link is the world's frame; the model states no
    target, so it is put 0.10 m in front of the camera at home, facing it."""
    arm = load_arm("panda", base_link="panda_link1")
    assert arm.n == 6 and arm.target_pose is None
    with SimScene(arm=arm) as scene:
        for q in _random_postures(arm, np.random.default_rng(5), 10):
            scene.set_configuration(q)
            np.testing.assert_allclose(scene.camera_pose(), arm.fk(q) @ arm.hand_eye, atol=1e-6, rtol=0)
        scene.set_configuration(arm.home)
        np.testing.assert_allclose(scene.camera_pose_above_target(0.10), scene.camera_pose(), atol=1e-6, rtol=0)


def test_loading_prints_nothing_on_stdout(capfd):
    """pybullet printf's its URDF warnings (the xArm's inertias): they go to stderr, stdout stays for --json."""
    with SimScene(arm=load_arm("xarm6")):
        pass
    out, err = capfd.readouterr()
    assert out == "" and "inertia" in err


@pytest.mark.parametrize("name", SHIPPED_ARMS)
def test_sim_servo_converges_on_every_shipped_arm(name, capsys):
    """Two random starts, the default features and resolver (the arm's shipped pose critic), the exact render:
    both end with the camera within 1 mm and 0.5°."""
    argv = ["servo", "--backend", "sim", "--robot", name, "--trials", "2", "--json"]
    assert cli.main(argv) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["robot"] == name and r["success"] == r["trials"] == 2 and r["resolver"] == "critic"
    assert r["max_position_error_mm"] < 1.0 and r["max_rotation_error_deg"] < 0.5
