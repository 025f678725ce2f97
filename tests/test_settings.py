"""`vservo.settings.ServoSettings`: one settings object, validated by meaning, shared by the CLI (its
flags' defaults and help), the pipeline and recordings."""
import dataclasses
import math
import subprocess
import sys

import pytest

from vservo.settings import DEFAULTS, FEATURE_SETS, POLARITIES, RESOLVERS, ServoSettings, SettingsError


def test_the_defaults_are_the_paper_free_six_dof_ones():
    assert (DEFAULTS.features, DEFAULTS.gain, DEFAULTS.max_linear, DEFAULTS.dt) == ("moments", 3.0, 0.2, 0.1)
    assert DEFAULTS.to_dict()["hand_eye"] == ServoSettings().hand_eye_matrix().tolist()


def test_the_cli_takes_its_defaults_and_help_from_the_settings(capsys):
    from vservo.cli import build_parser
    parser = build_parser()
    args = parser.parse_args(["servo"])
    for name in ("gain", "dt", "resolver", "task", "law"):
        assert getattr(args, name) == getattr(DEFAULTS, name), name
    # --features not given: the target's default set, the settings' (moments; points for a tag)
    assert args.features is None and ServoSettings(features=args.features).features == DEFAULTS.features
    with pytest.raises(SystemExit):
        parser.parse_args(["servo", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "moments (Tahri & Chaumette's 6-DOF set, the simulator then renders anti-aliased; default)" in text
    assert "paper (x_g, y_g, a, α: the paper's 4-DOF law, without ω_x, ω_y)" in text  # not "default"
    assert "servo gain K, 1/s (default 3)" in text and "control period, s (default 0.1)" in text
    assert "with --features paper the tilt of the start is held; default" in text


def test_the_choices_are_those_the_modules_implement():
    from hal.sim.trials import StartDistribution
    from vservo.commands.servo import START_FIELDS, TRIAL_DEFAULTS
    from vservo.resolution import resolver
    from vservo.resolution.critic import CRITIC_STEPS
    from vservo.settings import CRITIC_STEPS as SETTINGS_STEPS
    from vservo.vision import features, visual_features
    assert RESOLVERS == tuple(resolver.RESOLVERS) and POLARITIES == features.POLARITIES
    assert SETTINGS_STEPS == CRITIC_STEPS
    assert visual_features.FEATURE_SETS == FEATURE_SETS and visual_features.DEFAULT_FEATURE_SET == DEFAULTS.features
    start = StartDistribution()
    assert {name: getattr(start, field) for name, field in START_FIELDS.items()} == \
        {name: TRIAL_DEFAULTS[name] for name in START_FIELDS}


@pytest.mark.parametrize("changes, field, words", [
    ({"gain": -1}, "gain", "must be a number or 4 numbers in (0, 1000], got -1"),
    ({"gain": (1, 2)}, "gain", "must be a number or 4 numbers"),
    ({"gain": 10 ** 5000}, "gain", "got an integer of 5001 digits"),
    ({"dt": math.nan}, "dt", "must be a number in (0.001, 10], got nan"),
    ({"dt": True}, "dt", "must be a number"),
    ({"max_linear": 0}, "max_linear", "must be a number in (0, 10]"),
    ({"features": "sift"}, "features", "must be one of moments, paper, points, got 'sift'"),
    ({"interaction": None}, "interaction", "must be one of desired, current, mean"),
    ({"critic": ""}, "critic", "must be null or a file name"),
    ({"hand_eye": [[1, 0, 0]]}, "hand_eye", "must be a 4×4 list of numbers"),
    ({"task": "position"}, "task", "position is the paper's 4-DOF law"),  # with the default moments
    ({"critic_step": "fast"}, "critic_step", "must be null or one of plain, steered, got 'fast'"),
    ({"critic_step": "steered", "resolver": "pinv"}, "critic_step", "is the critic's: resolver pinv"),
])
def test_each_field_is_checked_by_meaning(changes, field, words):
    with pytest.raises(SettingsError) as exc:
        dataclasses.replace(DEFAULTS, **changes)
    assert exc.value.field == field and words in exc.value.problem
    assert str(exc.value).startswith(f"ServoSettings.{field} ")


def test_dicts_round_trip_and_unknown_fields_are_refused():
    s = ServoSettings(gain=[1, 2, 3, 4], dt=0.05, task="position", features="paper", hand_eye=DEFAULTS.hand_eye_matrix())
    assert s.gain == (1.0, 2.0, 3.0, 4.0) and isinstance(s.hand_eye, tuple)
    d = s.to_dict()
    assert d["gain"] == [1.0, 2.0, 3.0, 4.0] and ServoSettings.from_dict(d) == s
    with pytest.raises(ValueError, match=r"recording: unknown field\(s\) turbo"):
        ServoSettings.from_dict({"turbo": 1}, "recording")
    with pytest.raises(SettingsError, match=r"^recording\.dt must be"):
        ServoSettings.from_dict({"dt": "fast"}, "recording")
    assert ServoSettings.from_recording({"task": "position"}).features == "paper"  # made before feature sets
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.gain = 2.0


def test_the_servo_command_module_imports_no_loop_at_import_time():
    """`vservo servo --help` needs the parser only: no OpenCV, pybullet, pipeline, resolver or loop."""
    heavy = ("cv2", "pybullet", "vservo.loop.pipeline", "vservo.resolution.resolver", "vservo.loop.servo", "vservo.loop.sequence")
    code = f"import sys, vservo.commands.servo; print([m for m in {heavy!r} if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_robot_is_a_setting_checked_by_loading_it():
    """robot, base_link, tip_link: recorded, the default the PowerCube (not loaded from any file), another arm
    loaded when the settings are made; a bad one refused naming the field and why."""
    from vservo.settings import ServoSettings, SettingsError
    d = ServoSettings().to_dict()
    assert (d["robot"], d["base_link"], d["tip_link"]) == ("powercube", None, None)
    panda = ServoSettings(robot="panda")
    assert panda.arm().n == 7 and panda.arm().tip_link == "panda_hand"
    assert (panda.hand_eye_matrix() == panda.arm().hand_eye).all()
    assert ServoSettings.from_recording(panda.to_dict()).robot == "panda"
    for bad, words in (({"robot": "nope"}, "neither a shipped arm"), ({"robot": "panda", "tip_link": "zz"}, "'zz'"),
                       ({"tip_link": ""}, "link name")):
        with pytest.raises(SettingsError, match=words):
            ServoSettings(**bad)
