"""`vservo reach | train | evaluate | bench`: one JSON object on stdout, clean errors."""
import json

import numpy as np
import pytest

from vservo.cli import main
from vservo.resolution.critic import FuzzyCritic

FIELDS = {"within_0.5mm", "median_mm", "p99_mm", "max_mm", "limit_violations", "us_per_step"}


def run_json(capsys, *argv):
    assert main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_reach_paper_goal_within_half_a_millimetre(capsys, tmp_path):
    plot = tmp_path / "reach.png"
    r = run_json(capsys, "reach", "--start", "0.3,-0.15,0.1", "--goal", "0.4,0.1,0.2", "--plot", str(plot))
    assert len(r["steps"]) == 11 and r["steps"][0]["error_mm"] > 100
    assert r["final_error_mm"] < 0.5 and r["limit_violations"] == 0
    assert plot.stat().st_size > 10_000


def test_reach_refuses_bad_points(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["reach", "--goal", "0.4,0.1"])
    assert exit_.value.code == 2 and "three finite numbers X,Y,Z" in capsys.readouterr().err


def test_train_writes_a_loadable_critic(capsys, tmp_path):
    out = tmp_path / "c.npz"
    r = run_json(capsys, "train", "--out", str(out), "--points", "2000", "--steps", "5", "--zones", "3",
                 "--premises", "position")
    assert r["rules"] == 27 and r["transitions"] == len(r["passes"]) * (2000 // 5) * 5
    c = FuzzyCritic.load(out)
    assert c.grid.zones == (3, 3, 3) and c.settings["training"]["steps"] == 5


def test_train_writes_a_posture_critic_by_default(capsys, tmp_path):
    out = tmp_path / "p.npz"
    r = run_json(capsys, "train", "--out", str(out), "--points", "1000", "--steps", "5", "--zones", "2,3,2,3,2",
                 "--fit-postures", "500", "--validation", "50")
    assert r["premises"] == "posture" and r["rules"] == 72 and r["q"] == 1000.0 and 0 < r["riccati_fit_residual"] < 1
    c = FuzzyCritic.load(out)
    assert c.grid.premises == "posture" and c.grid.zones == (2, 3, 2, 3, 2) and c.settings["riccati_fit"]["postures"] == 500


def test_train_pose_task_fits_a_posture_critic_over_the_pose_envelope(capsys, tmp_path):
    out = tmp_path / "pose.npz"
    r = run_json(capsys, "train", "--task", "pose", "--out", str(out), "--points", "600", "--steps", "4",
                 "--zones", "2,3,2,3,2", "--fit-postures", "400", "--validation", "20")
    assert r["task"] == "pose" and r["premises"] == "posture" and 0 < r["riccati_fit_residual"] < 1
    c = FuzzyCritic.load(out)
    assert c.Q.shape == (6, 6) and c.settings["riccati_fit"]["family"] == "envelope"
    assert c.settings["training"]["postures"] == "envelope"


def test_evaluate_keys_every_resolver(capsys):
    out = run_json(capsys, "evaluate", "--pairs", "20", "--seed", "3", "--resolvers", "critic,pinv,dls,lqr")
    assert out["seed"] == 3 and out["pairs"] == 20 and out["postures"] == "home"
    assert out["critic"].endswith("posture_critic.npz") and out["Q"] == (1000 * np.eye(3)).tolist()
    r = out["results"]["home"]
    assert set(r) == {"critic", "pinv", "dls", "lqr"}
    for name, stats in r.items():
        assert FIELDS <= set(stats), name
        assert stats["diverged"] == 0
    assert r["pinv"]["within_0.5mm"] == 1.0 and r["critic"]["median_mm"] < 0.5


def test_evaluate_both_posture_families(capsys):
    r = run_json(capsys, "evaluate", "--pairs", "10", "--postures", "both", "--resolvers", "critic")["results"]
    assert set(r) == {"home", "random"} and r["random"]["critic"]["diverged"] == 0


def test_bench_quick_resolver_section(capsys):
    r = run_json(capsys, "bench", "--only", "resolver", "--quick")["resolver"]
    rows = r["position"]["rows"]
    assert set(r) == {"position", "pose", "met", "secondary"}
    assert set(rows) == {"pinv", "critic", "dls", "lqr"} and rows["pinv"]["ratio"] == 1.0
    secondary = r["secondary"]  # the pose step with posture: the shipped pose critic's trained costate
    assert secondary["trained"] and set(secondary["rows"]) == {"pinv", "critic, costate", "critic, gradient law",
                                                               "critic, none", "dls"}
    assert all(np.isfinite(v["median_us"]) and v["median_us"] > 0 for v in rows.values())
    for task in ("position", "pose"):  # a verdict for each target (its value depends on the machine's load)
        v = r[task]
        assert v["meets_half_pinv"] == (v["critic_per_pinv"] <= 0.5)
        assert v["meets_below_dls"] == (v["critic_per_dls"] < 1)
