"""`vservo bench`: a failing section is reported beside those that ran, and the bench goes on."""
import json

from vservo.cli import main


def test_bench_json_reports_the_sections_that_ran_and_the_one_that_failed(capsys, monkeypatch):
    def broken(quick):
        raise RuntimeError("the section\nbroke")
    monkeypatch.setattr("vservo.bench.resolver.run", lambda quick: ({"met": True}, "resolver table"))
    monkeypatch.setattr("vservo.bench.kinematics.run", broken)
    monkeypatch.setattr("vservo.bench.training.run", lambda quick: ({"rate": 1.0}, "training table"))
    status = main(["bench", "--only", "resolver", "--only", "kinematics", "--only", "training", "--json"])
    out, err = capsys.readouterr()
    assert status == 1
    assert json.loads(out) == {"robot": "powercube", "joints": 7, "resolver": {"met": True},
                               "kinematics": {"error": "RuntimeError: the section broke"},
                               "training": {"rate": 1.0}, "failed": ["kinematics"]}
    assert "bench: 1 section(s) failed: kinematics" in err


def test_bench_text_shows_the_failure_in_place(capsys, monkeypatch):
    def broken(quick):
        raise MemoryError("too big")
    monkeypatch.setattr("vservo.bench.resolver.run", broken)
    monkeypatch.setattr("vservo.bench.training.run", lambda quick: ({}, "training table"))
    assert main(["bench", "--only", "resolver", "--only", "training"]) == 1
    assert capsys.readouterr().out.splitlines() == ["resolver: FAILED: MemoryError: too big", "", "training table"]
