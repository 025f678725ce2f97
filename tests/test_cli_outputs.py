"""Outputs checked before any work (`cli_types.output_path` / `output_folder`), nothing half-written
left behind, strict JSON, and the inputs refused by meaning with the option or field named."""
import argparse
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from vservo import cli, cli_types
from vservo.cli import main
from vservo.cli_types import PLOT_SUFFIXES, output_folder, output_path, output_snapshot, remove_new_outputs


def usage_error(capsys, argv) -> str:
    """The last stderr line of a parse-time refusal (exit 2)."""
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    return capsys.readouterr().err.strip().splitlines()[-1]


def strict_loads(text: str):
    def refuse(token):
        raise AssertionError(f"non-strict JSON token {token}")
    return json.loads(text, parse_constant=refuse)


# ---------------------------------------------------------------------------- output types
def test_plot_suffixes_are_what_matplotlib_writes():
    from matplotlib.backend_bases import FigureCanvasBase
    assert {s.lstrip(".") for s in PLOT_SUFFIXES} == set(FigureCanvasBase.get_supported_filetypes())


@pytest.mark.parametrize("name, words", [("{tmp}", "is a folder, not a file"),
                                         ("/dev/full", "is not a regular file"),
                                         ("{tmp}/p.xyz", "the file name must end in .png, .pdf, .svg"),
                                         ("{tmp}/missing/p.png", "does not exist (it is not created)"),
                                         ("/proc/p.png", "folder /proc is not writable (it takes no new files)"),
                                         ("", "an empty file name")])
def test_plot_paths_are_refused_before_any_work(capsys, tmp_path, name, words):
    image = tmp_path / "img.png"  # never read: the refusal comes first
    err = usage_error(capsys, ["features", str(image), "--plot", name.format(tmp=tmp_path)])
    assert err.startswith("vservo features: error: argument --plot: ") and words in err


def test_an_existing_plot_needs_force(capsys, tmp_path, monkeypatch):
    plot = tmp_path / "old.png"
    plot.write_bytes(b"keep me")
    monkeypatch.setattr("vservo.resolution.evaluation.run_to_goal", lambda *a: pytest.fail("ran before the refusal"))
    assert main(["reach", "--plot", str(plot)]) == 2
    assert "--plot " + str(plot) + ": the file exists (--force overwrites it)" in capsys.readouterr().err
    assert plot.read_bytes() == b"keep me"


def test_reach_plots_in_the_format_its_suffix_names(capsys, tmp_path):
    assert main(["reach", "--steps", "2", "--plot", str(tmp_path / "r.pdf")]) == 0
    assert (tmp_path / "r.pdf").read_bytes().startswith(b"%PDF")


def test_features_plots_in_the_format_its_suffix_names(capsys, tmp_path):
    import cv2
    image = np.full((60, 80), 255, np.uint8)
    cv2.rectangle(image, (30, 20), (50, 40), 0, -1)
    cv2.imwrite(str(tmp_path / "t.png"), image)
    assert main(["features", str(tmp_path / "t.png"), "--plot", str(tmp_path / "f.svg")]) == 0
    assert b"<svg" in (tmp_path / "f.svg").read_bytes()[:1000]


@pytest.mark.parametrize("name, words", [("{tmp}/file", "is a file, not a folder"),
                                         ("/dev/full", "is a device, a pipe or a socket, not a folder"),
                                         ("/proc/rec", "folder /proc is not writable (it takes no new files)"),
                                         ("{tmp}/no/rec", "folder {tmp}/no does not exist")])
def test_output_folders_are_refused_by_meaning(tmp_path, name, words):
    (tmp_path / "file").write_text("x")
    with pytest.raises(argparse.ArgumentTypeError) as refused:
        output_folder()(name.format(tmp=tmp_path))
    assert words.format(tmp=tmp_path) in str(refused.value)


def _parser():
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=output_path((".txt",)))
    parser.add_argument("--record", type=output_folder())
    parser.add_argument("--force", action="store_true")
    return parser


def test_a_non_empty_folder_needs_force_an_empty_one_does_not(tmp_path):
    parser = _parser()
    (tmp_path / "rec").mkdir()
    cli_types.check_outputs(parser, parser.parse_args(["--record", str(tmp_path / "rec")]))
    (tmp_path / "rec" / "old").write_text("x")
    with pytest.raises(ValueError, match="--record .*rec: the folder exists and is not empty"):
        cli_types.check_outputs(parser, parser.parse_args(["--record", str(tmp_path / "rec")]))
    cli_types.check_outputs(parser, parser.parse_args(["--record", str(tmp_path / "rec"), "--force"]))


def test_what_a_failed_run_wrote_is_removed_and_nothing_else(tmp_path):
    parser = _parser()
    rec, full = tmp_path / "rec", tmp_path / "full"
    rec.mkdir()
    full.mkdir()
    (full / "kept").write_text("before")
    args = parser.parse_args(["--out", str(tmp_path / "o.txt"), "--record", str(rec), "--force"])
    before = output_snapshot(parser, args)
    (tmp_path / "o.txt").write_text("half")
    (rec / "trial_000").mkdir()
    (rec / "trial_000" / "frame.png").write_bytes(b"x")
    (rec / "sequence.json").write_text("{")
    assert sorted(remove_new_outputs(before)) == sorted([tmp_path / "o.txt", rec / "sequence.json", rec / "trial_000"])
    assert rec.is_dir() and list(rec.iterdir()) == []
    # a folder that held files: what the run wrote there cannot be told from what others wrote, it is left
    before = output_snapshot(parser, parser.parse_args(["--record", str(full), "--force"]))
    (full / "kept").write_text("changed")
    (full / "new").write_text("x")
    assert remove_new_outputs(before) == [] and sorted(p.name for p in full.iterdir()) == ["kept", "new"]


def test_a_new_folder_is_removed_whole_an_untouched_file_is_kept(tmp_path):
    parser = _parser()
    (tmp_path / "o.txt").write_text("old")
    args = parser.parse_args(["--out", str(tmp_path / "o.txt"), "--record", str(tmp_path / "new"), "--force"])
    before = output_snapshot(parser, args)
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "a").write_text("x")
    assert remove_new_outputs(before) == [tmp_path / "new"]
    assert not (tmp_path / "new").exists() and (tmp_path / "o.txt").read_text() == "old"


def test_a_failing_command_leaves_no_partial_plot(capsys, tmp_path, monkeypatch):
    plot = tmp_path / "reach.png"

    def half_written(run, goal, path, title=""):
        Path(path).write_bytes(b"\x89PNG half")
        raise OSError(28, "No space left on device")
    monkeypatch.setattr("vservo.outputs.plots.plot_reach", half_written)
    assert main(["reach", "--steps", "1", "--plot", str(plot)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert not plot.exists()
    assert err == [f"vservo reach: error: [Errno 28] No space left on device (removed the incomplete {plot})"]


# ---------------------------------------------------------------------------- strict JSON
def test_dumps_turns_every_non_finite_number_into_null():
    doc = {"a": math.nan, "b": [math.inf, -math.inf, 1.5], "c": np.array([1.0, np.nan]), "d": np.float32("nan"),
           "e": (np.int64(3), Path("x/y")), 4: None}
    assert strict_loads(cli.dumps(doc)) == {"a": None, "b": [None, None, 1.5], "c": [1.0, None], "d": None,
                                            "e": [3, "x/y"], "4": None}
    with pytest.raises(TypeError, match="not JSON serialisable: object"):
        cli.dumps({"x": object()})


def test_features_json_of_an_image_without_a_target_is_strict_with_nulls(capsys, tmp_path):
    import cv2
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((60, 80), 255, np.uint8))
    assert main(["features", str(tmp_path / "blank.png"), "--json"]) == 0
    out = capsys.readouterr().out
    assert "NaN" not in out
    features = strict_loads(out)["features"]
    assert features["valid"] is False and features["reason"]
    assert None in features.values()


# ---------------------------------------------------------------------------- inputs named
@pytest.mark.parametrize("value, words", [("critic,critic", "'critic' is given twice"),
                                          ("pinv,,dls", "entry 2 is empty"),
                                          ("pinv,", "entry 2 is empty"),
                                          ("critic,magic", "unknown name 'magic'")])
def test_evaluate_resolvers_refuse_repeated_empty_and_unknown_names(capsys, value, words):
    err = usage_error(capsys, ["evaluate", "--resolvers", value])
    assert err.startswith(f"vservo evaluate: error: argument --resolvers: '{value}': {words}")
    assert "a comma-separated subset of critic, pinv, dls, lqr, each once" in err


@pytest.mark.parametrize("argv, words", [(["evaluate", "--seed", "-1"], "argument --seed: -1 is outside 0..4,294,967,295"),
                                         (["train", "--out", "c.npz", "--seed", "x"], "argument --seed: 'x' is not an integer"),
                                         (["evaluate", "--ray", "nonsense"],
                                          "argument --ray: 'nonsense': expected local, auto, HOST:PORT or ray://HOST:PORT"),
                                         (["train", "--out", "c.npz", "--ray", "host:99999"],
                                          "argument --ray: 'host:99999': expected local")])
def test_bad_values_name_their_option(capsys, argv, words):
    assert words in usage_error(capsys, argv)


def test_urdf_defaults_to_the_current_folder(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit):
        main(["urdf", "--help"])
    assert "default: powercube.urdf in the current folder" in " ".join(capsys.readouterr().out.split())
    assert main(["urdf", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["path"] == "powercube.urdf"
    assert (tmp_path / "powercube.urdf").stat().st_size > 1000
    assert main(["urdf"]) == 2  # exists now: --force overwrites
    assert "--out powercube.urdf: the file exists" in capsys.readouterr().err
    assert os.listdir(tmp_path) == ["powercube.urdf"]
