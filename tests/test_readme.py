"""The README's library example runs as written (the first ```python block after "As a library")."""
import re
import runpy
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _library_blocks() -> list[str]:
    text = README.read_text()
    return re.findall(r"```python\n(.*?)```", text[text.index("As a library"):], flags=re.S)


def test_the_simulator_example_runs_as_written_and_converges(tmp_path, capsys):
    script = tmp_path / "example.py"
    script.write_text(_library_blocks()[0])
    runpy.run_path(str(script), run_name="__main__")
    converged, iterations, *_ = capsys.readouterr().out.split()
    assert converged == "True" and 0 < int(iterations) < 100


def test_the_real_arm_example_names_what_the_api_takes():
    """The hardware block cannot run here; what it calls exists with the keywords it uses."""
    import inspect

    from hal.opencv_camera import open_opencv_camera
    from hal.powercube.driver import open_powercube
    block = _library_blocks()[1]
    taken = set(inspect.signature(open_powercube).parameters)
    for keyword in ("interface", "channel", "bitrate", "module_ids", "bus_options", "enable"):
        assert f"{keyword}=" in block and keyword in taken, keyword
    assert "intrinsics" in inspect.signature(open_opencv_camera).parameters
    compile(block, "README.md", "exec")
