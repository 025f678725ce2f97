"""The confirmation before a bus arm moves (`vservo.commands.rig.confirm`): the chain shown as it is,
asked before a reset, left as found after a no; `--yes` resets only with `--reset`; the prompt's
rendering of `describe()` in a person's units.  Against a recording fake, and against the emulated
PowerCube and CiA 402 chains on the virtual bus (the real drivers opened with `enable=False`)."""
import argparse
import io
import uuid

import numpy as np
import pytest
from fakes import FakeRobot

from hal import open_robot
from rigmodel.kinematics import HOME
from vservo.commands.rig import confirm, render_description

HALT_WHY = "modules 1, 2, 3, 4, 5, 6, 7 HALTED (halt() was called)"


class Chain(FakeRobot):
    """A bus chain that records `enable()` and says why it needs a reset (`why`, None: it does not)."""

    name = "powercube"

    def __init__(self, why=None, state="halted"):
        super().__init__()
        self.why, self.joint_state, self.enables = why, state, []
        self.enabled = False

    def needs_reset(self):
        return self.why

    def enable(self, reset=False, home=False):
        self.enables.append((reset, home))

    def describe(self):
        d = super().describe()
        d["bus"] = {"interface": "virtual", "channel": "c1"}
        for j in d["joints"]:
            j.update(id=j["joint"], state=self.joint_state if self.why else "ready",
                     flags=["HALTED", "HOME_OK"] if self.why else ["HOME_OK"])
        return d


def args(**given):
    return argparse.Namespace(**{"backend": "powercube", "yes": False, "reset": False, "home": False, **given})


def ask(robot, answer, **given):
    out = io.StringIO()
    try:
        confirm(robot, args(**given), io.StringIO(answer), out)
    finally:
        ask.text = out.getvalue()


@pytest.mark.parametrize("answer", ["n\n", "\n", "", "yes please\n"])
def test_anything_but_yes_sends_nothing(answer):
    robot = Chain(HALT_WHY)
    with pytest.raises(ValueError, match="not confirmed: nothing was sent, the chain is as it was found"):
        ask(robot, answer)
    assert robot.enables == [] and robot.sent == [] and robot.halts == 0
    assert f"The chain is halted ({HALT_WHY}). Reset it and move? [y/N]" in ask.text


def test_a_halted_chain_is_shown_halted_and_reset_after_a_yes():
    robot = Chain(HALT_WHY)
    ask(robot, "y\n", home=True)
    assert robot.enables == [(True, True)]
    assert "halted (HALTED, HOME_OK)" in ask.text and f"needs a reset: {HALT_WHY}" in ask.text


def test_a_faulted_chain_is_called_faulted():
    robot = Chain("node 4: FAULT (EMCY 0x8611 following error)", state="fault")
    ask(robot, "Y\n")
    assert "The chain is faulted (node 4: FAULT (EMCY 0x8611 following error)). Reset it and move?" in ask.text
    assert robot.enables == [(True, False)]


def test_a_ready_chain_is_asked_to_move_and_enabled_without_a_reset():
    robot = Chain()
    ask(robot, "yes\n")
    assert ask.text.rstrip().endswith("Move it? [y/N]") and "Reset" not in ask.text
    assert robot.enables == [(False, False)]


def test_yes_without_reset_refuses_a_halted_chain_naming_why():
    robot = Chain(HALT_WHY)
    with pytest.raises(ValueError, match=r"powercube: the chain is halted \(modules 1, .*\): not reset without "
                                         r"--reset \(pass --yes --reset"):
        ask(robot, "", yes=True)
    assert robot.enables == [] and ask.text == ""


def test_yes_with_reset_resets_and_yes_alone_enables_a_ready_chain():
    halted, ready = Chain(HALT_WHY), Chain()
    ask(halted, "", yes=True, reset=True)
    ask(ready, "", yes=True)
    assert halted.enables == [(True, False)] and ready.enables == [(False, False)]


def test_the_in_process_emulated_chain_is_not_asked_but_follows_the_reset_rule():
    robot = Chain(HALT_WHY)
    robot.emulated = True
    with pytest.raises(ValueError, match="not reset without --reset"):
        ask(robot, "")
    ask(robot, "", reset=True)
    assert robot.enables == [(True, False)] and ask.text == ""


def test_the_simulator_is_not_asked():
    robot = Chain(HALT_WHY)
    ask(robot, "", backend="sim")
    assert robot.enables == [] and ask.text == ""


def _described(backend: str, bus: dict, state="ready", flags=("HOME_OK",)) -> dict:
    return {"backend": backend, "bus": bus, "halted": None,
            "joints": [{"joint": j, "id": j + (1 if backend == "cia402" else 0), "position_deg": -12.3456 * j,
                        "lower_deg": -160.0, "upper_deg": 160.0, "max_velocity_deg_s": 57.29578,
                        "state": state, "flags": list(flags)} for j in range(1, 8)]}


@pytest.mark.parametrize("backend, bus, head", [
    ("powercube", {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 1000000},
     "vservo: about to move this arm: powercube on interface pcan, channel PCAN_USBBUS1, 1000000 bit/s"),
    ("cia402", {"interface": "socketcan", "channel": "can0"},
     "vservo: about to move this arm: cia402 on interface socketcan, channel can0"),
])
def test_rendering_is_one_bus_line_and_a_joint_table_in_degrees(backend, bus, head):
    lines = render_description(_described(backend, bus)).splitlines()
    assert lines[0] == head and "None" not in "\n".join(lines)
    assert lines[1].split() == ["joint", "id", "position", "°", "lower", "°", "upper", "°", "max", "°/s", "state"]
    assert len(lines) == 2 + 7
    first = lines[2].split()
    assert first == ["1", "1" if backend == "powercube" else "2", "-12.35", "-160.00", "160.00", "57.30", "ready"]
    assert len({len(line) for line in lines[2:]}) == 1  # aligned columns


def test_rendering_names_the_flags_of_joints_that_are_not_ready_and_why():
    d = _described("cia402", {"interface": "virtual", "channel": "x"}, state="fault", flags=("FAULT",))
    d["halted"] = "node 2: FAULT (EMCY 0x8611)"
    text = render_description(d)
    assert text.count("fault (FAULT)") == 7 and text.endswith("needs a reset: node 2: FAULT (EMCY 0x8611)")


# ---------------------------------------------------------------- the emulated chains, real drivers

#: backend → (emulator factory module, the ids option of open_robot, ids)
EMULATED = {"powercube": ("hal.powercube.emulator", "module_ids", list(range(1, 8))),
            "cia402": ("hal.cia402.emulator", "node_ids", list(range(2, 9)))}
START = HOME + np.radians([10.0, -5.0, 20.0, -15.0, 30.0, -25.0, 40.0])
#: A fault in the third joint's module / drive, as the hardware reports one.
INJECT = {"powercube": lambda emu: emu.inject_error(3), "cia402": lambda emu: emu.inject_emcy(4, 0x2310)}


class Emulated:
    """An emulated chain at START on a virtual bus of its own; `open()` the real driver on it, reading only."""

    def __init__(self, backend: str):
        import importlib
        module, self.ids_option, self.ids = EMULATED[backend]
        self.backend, self.channel = backend, f"confirm-{backend}-{uuid.uuid4().hex[:8]}"
        self.emu = importlib.import_module(module).start_emulated_chain("virtual", self.channel, self.ids, START)
        self.robots = []

    def open(self):
        robot = open_robot(self.backend, interface="virtual", channel=self.channel, **{self.ids_option: self.ids},
                           enable=False)
        self.robots.append(robot)
        return robot

    def state(self) -> dict:
        """What a Reset, a fault reset, an enable or motion would change: each module's state word, or
        each drive's CiA 402 state, and the joint angles."""
        emu = self.emu
        states = emu.state_words() if self.backend == "powercube" else {n: s.name for n, s in emu.states().items()}
        return {"states": states, "positions": np.round(emu.positions(), 9).tolist()}

    def close(self) -> None:
        for robot in self.robots:
            robot.close()
        self.emu.stop()


@pytest.fixture(params=list(EMULATED))
def chain(request):
    c = Emulated(request.param)
    try:
        yield c
    finally:
        c.close()


def joint_rows(text: str) -> list[list[str]]:
    lines = text.splitlines()
    assert lines[1].split() == ["joint", "id", "position", "°", "lower", "°", "upper", "°", "max", "°/s", "state"]
    return [line.split() for line in lines[2:9]]


def test_the_prompt_shows_each_joint_in_degrees_with_limits_and_state(chain):
    robot = chain.open()
    before = chain.state()
    with pytest.raises(ValueError, match="not confirmed"):
        ask(robot, "n\n", backend=chain.backend)
    text = ask.text
    assert text.startswith(f"vservo: about to move this arm: {chain.backend} on interface virtual, "
                           f"channel {chain.channel}\n")
    assert "None" not in text and "counts_per_radian" not in text and "bit/s" not in text  # no bitrate on virtual
    for j, (cells, q) in enumerate(zip(joint_rows(text), START), start=1):
        assert cells[:3] == [str(j), str(chain.ids[j - 1]), f"{np.degrees(q):.2f}"], cells
        lower, upper, vmax = map(float, cells[3:6])
        assert lower < np.degrees(q) < upper and vmax == pytest.approx(60.0)  # the model's 60°/s
        assert cells[6] in ("ready", "disabled"), cells  # the state of each module / drive, as it is
    assert text.splitlines()[9] == "Move it? [y/N] "
    assert chain.state() == before  # a no leaves the chain exactly as it was found


def test_a_faulted_chain_is_shown_as_it_is_left_so_after_a_no_and_reset_after_a_yes(chain):
    INJECT[chain.backend](chain.emu)
    faulted = chain.state()
    robot = chain.open()
    with pytest.raises(ValueError, match="not confirmed"):
        ask(robot, "n\n", backend=chain.backend)
    text = ask.text
    rows = joint_rows(text)
    assert rows[2][6] == "fault" and rows[2][7].startswith("("), rows[2]  # the third joint, with its flags
    assert "needs a reset: " in text and "The chain is faulted (" in text and "Reset it and move? [y/N]" in text
    assert "None" not in text
    assert chain.state() == faulted  # no Reset, no fault reset sent before the answer
    robot.close()
    robot = chain.open()
    ask(robot, "y\n", backend=chain.backend)
    assert robot.needs_reset() is None and chain.state()["states"] != faulted["states"]


def test_yes_without_reset_refuses_a_faulted_chain_and_sends_nothing(chain):
    INJECT[chain.backend](chain.emu)
    faulted = chain.state()
    robot = chain.open()
    with pytest.raises(ValueError, match=f"{chain.backend}: the chain is faulted .*: not reset without --reset"):
        ask(robot, "", backend=chain.backend, yes=True)
    assert chain.state() == faulted


@pytest.mark.parametrize("backend, first", [("powercube", 1), ("cia402", 2)])
def test_the_rig_opens_the_chain_of_the_arm_the_options_name(backend, first):
    """--robot xarm6 on the virtual bus: an emulated chain of 6 modules / drives at the xArm's home, the driver
    opened with that model (its limits, 6 ids from the backend's first); confirmed, it moves."""
    from rigmodel import load_arm
    from vservo.commands.rig import bus_robot
    xarm = load_arm("xarm6")
    args = argparse.Namespace(backend=backend, interface="virtual", channel=None, bitrate=None, bus_option=[],
                              modules=None, nodes=None, can_log=None, eds=None, heartbeat_timeout=None,
                              robot="xarm6", base_link=None, tip_link=None, yes=True, reset=False, home=False)
    with bus_robot(args) as robot:
        assert robot.emulated and robot.arm.name == "xarm6" and robot.n_joints == 6
        assert [j["id"] for j in robot.describe()["joints"]] == list(range(first, first + 6))
        np.testing.assert_allclose(robot.joint_positions(), xarm.home, rtol=0, atol=1e-5)
        np.testing.assert_allclose(robot.limits.upper, xarm.limits.upper, rtol=0, atol=1e-6)
        confirm(robot, args)
        robot.move_to(xarm.home + 0.01, 0.1)
        robot.wait()
