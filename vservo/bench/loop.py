"""Bench section "loop": where a closed-loop iteration's time goes, and iterations/s at 320×240.

Runs `vservo servo` trials (seeded random starts, default settings, 320×240 camera) on the
pybullet simulator (joint position control) and through the virtual CAN bus (driver +
emulated chain, streamed at the control period), and reports the median time per stage —
grab (render), features, control (law + twist transforms), resolver, hal (move_to, and
in the simulator its wait) — their share of the iteration's work, and closed-loop
iterations per second (iterations / wall time of the loops; the CAN loop is paced at dt,
so its rate is 1/dt when the work fits in the period).  Target: ≥ 30 iterations/s in the
simulator, judged with the paper's feature set: the loop's own work.  The default 6-DOF set asks
the simulated camera for a 4× supersampled (anti-aliased) render, which alone takes most of an
iteration; its row is shown beside.
"""
from __future__ import annotations

from vservo.cli import build_parser
from vservo.commands.servo import run as run_servo
from vservo.pipeline import STAGES

CASES = {"sim, paper set": ["--backend", "sim", "--features", "paper"], "sim": ["--backend", "sim"],
         "powercube virtual": ["--backend", "powercube", "--interface", "virtual"],
         "cia402 virtual": ["--backend", "cia402", "--interface", "virtual"]}
JUDGED = "sim, paper set"
TARGET_IT_S = 30.0


def run(quick: bool):
    trials = "2" if quick else "10"
    result, lines = {}, ["closed loop per iteration at 320×240 (median ms per stage, share of the sum)"]
    lines.append(f"  {'':<20}" + "".join(f"{s:>14}" for s in STAGES) + f"{'iter/s':>10}")
    for name, argv in CASES.items():
        args = build_parser().parse_args(["servo", *argv, "--trials", trials, "--profile"])
        s = run_servo(args)
        prof = s["profile_ms"]
        total = sum(prof.values())
        result[name] = {"stages_ms": prof, "iterations_per_s": s["iterations_per_s"],
                        "iterations": int(sum(t["iterations"] for t in s["per_trial"]))}
        lines.append(f"  {name:<20}" + "".join(f"{prof[st]:>8.3f} ({100 * prof[st] / total:>2.0f}%)" for st in STAGES)
                     + f"{s['iterations_per_s']:>10.0f}")
    sim = result[JUDGED]["iterations_per_s"]
    result["meets_30_it_s"] = sim >= TARGET_IT_S
    lines.append(f"  target ≥ {TARGET_IT_S:.0f} iterations/s in the simulator ({JUDGED}): {sim:.0f} → "
                 f"{'met' if result['meets_30_it_s'] else 'NOT met'}")
    return result, "\n".join(lines)
