"""Both emulators speak the rig's vocabulary: python-can's short options and --bus-kwargs, one word
("unreferenced") for modules and drives that need homing, and a description in their --help."""
import pytest

from vservo.cli import build_parser


def _parse(argv):
    parser = build_parser()
    parser.subcommands  # noqa: B018 — placeholders; parse_args loads the command's parser
    return parser.parse_args(argv)


@pytest.mark.parametrize("command", ["emulate-powercube", "emulate-cia402"])
def test_python_can_spelling_and_unreferenced(command):
    args = _parse([command, "-i", "udp_multicast", "-c", "239.74.1.2", "-b", "1000000",
                   "--bus-kwargs", "port=47000", "hop_limit=2", "--unreferenced"])
    assert (args.interface, args.channel, args.bitrate) == ("udp_multicast", "239.74.1.2", 1_000_000)
    assert dict(args.bus_option) == {"port": 47000, "hop_limit": 2} and args.unreferenced


def test_the_old_powercube_spelling_still_works():
    assert _parse(["emulate-powercube", "--unhomed"]).unreferenced


@pytest.mark.parametrize("command", ["emulate-powercube", "emulate-cia402"])
def test_help_says_what_the_command_is_for(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args([command, "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert exit_.value.code == 0 and "without hardware" in out and "--unhomed" not in out


def test_the_constants_stated_for_help_are_the_emulators():
    from hal.cia402.bus import default_node_ids
    from hal.powercube import emulator
    from vservo.commands import emulate_powercube
    from vservo.commands.rig_options import virtual_ids
    assert emulate_powercube.WATCHDOG_TIMEOUT == emulator.WATCHDOG_TIMEOUT
    assert virtual_ids("cia402", 6) == default_node_ids(6) == [2, 3, 4, 5, 6, 7]
