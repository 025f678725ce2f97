"""Bench section "loop": where a closed-loop iteration's time goes, and iterations/s at 320×240.

Runs `vservo servo` trials (seeded random starts, default settings, 320×240 camera) on the
pybullet simulator (joint position control) and through the virtual CAN bus (driver +
emulated chain, streamed at the control period), and reports the median time per stage —
grab (render), features, control (law + twist transforms), resolver, hal (move_to, and
in the simulator its wait) — their share of the iteration's work, and closed-loop
iterations per second (iterations / wall time of the loops; the CAN loop is paced at dt,
so its rate is 1/dt when the work fits in the period).  Targets, in the simulator:

- ≥ 30 iterations/s judged with the paper's feature set: the loop's own work;
- the default 6-DOF set with the default render (`--render exact`: the target at exact pixel
  coverage) ≥ 4× the iterations/s of the same trials (seeds, starts) with the former render
  (`--render supersampled`, 4× supersampled), run beside it in this process:
  ratio = iterations/s(exact) / iterations/s(supersampled).
"""
from __future__ import annotations

from vservo.cli import build_parser
from vservo.commands.servo import run as run_servo
from vservo.loop.pipeline import STAGES

CASES = {"sim, paper set": ["--backend", "sim", "--features", "paper"], "sim": ["--backend", "sim"],
         "sim, supersampled": ["--backend", "sim", "--render", "supersampled"],
         "powercube virtual": ["--backend", "powercube", "--interface", "virtual"],
         "cia402 virtual": ["--backend", "cia402", "--interface", "virtual"]}
JUDGED = "sim, paper set"
TARGET_IT_S = 30.0
#: The render ratio: the default (exact) 6-DOF loop over the former (supersampled) one, and its target.
RENDER_RATIO = ("sim", "sim, supersampled")
TARGET_RATIO = 4.0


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
    lines.append(_render_ratio(result))
    return result, "\n".join(lines)


def _render_ratio(result: dict) -> str:
    """Sets result["render_ratio"] = iterations/s(exact) / iterations/s(supersampled) of the default 6-DOF
    loop and result["meets_4x"] = ratio ≥ TARGET_RATIO; returns the line that says so."""
    new, old = (result[name]["iterations_per_s"] for name in RENDER_RATIO)
    result["render_ratio"] = new / old
    result["meets_4x"] = result["render_ratio"] >= TARGET_RATIO
    return (f"  target ≥ {TARGET_RATIO:.0f}× the former render's iterations/s, default 6-DOF set ({RENDER_RATIO[0]} "
            f"/ {RENDER_RATIO[1]}): {new:.0f} / {old:.0f} = {result['render_ratio']:.1f}× → "
            f"{'met' if result['meets_4x'] else 'NOT met'}")
