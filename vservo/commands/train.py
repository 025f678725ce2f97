"""`vservo train`: SNAC-train the T-S fuzzy critic (paper section III) and save it.

Everything is checked before the training starts — the flags by meaning, the output file
(its folder must exist; an existing file needs --force) and the memory the fit will need —
so a bad input fails at once, not after the training.  Ctrl-C stops it with one line and
writes nothing.
"""
from __future__ import annotations

import numpy as np
from tqdm import tqdm

from rigmodel.kinematics import HOME, PowerCube
from vservo.cli import add_json_flag
from vservo.cli_types import (
    HelpFormatter,
    add_force_flag,
    bounded_float,
    bounded_int,
    float_list,
    output_path,
    positive_float,
    seed,
)
from vservo.critic import FuzzyCritic, FuzzyGrid
from vservo.snac import MAX_POINTS, MAX_RADIUS, MAX_STEPS, ArmPlant, PosePlant, TrainingConfig, check_resources, train

#: The visual servo's pose steps are local: zones up to 10 cm (and 0.2 rad, see PosePlant).
POSE_RADII = (0.02, 0.05, 0.1)


def register(sub):
    p = sub.add_parser("train", help="train the fuzzy critic by SNAC (Riccati start) and save it as .npz",
                       formatter_class=HelpFormatter, description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=output_path((".npz",)), metavar="F.npz",
                   help="output critic file (its folder must exist)")
    add_force_flag(p)
    p.add_argument("--points", type=bounded_int(1, MAX_POINTS), default=500_000,
                   help="operating points N_D over all zones")
    p.add_argument("--steps", type=bounded_int(1, MAX_STEPS), default=50, help="steps N from each point")
    p.add_argument("--zones", type=bounded_int(2, FuzzyGrid.max_zones()), default=5, help="fuzzy zones per axis")
    p.add_argument("--q", type=positive_float(1e6), default=10.0, help="Q = q·I (metres⁻²); the paper used 1")
    p.add_argument("--r", type=positive_float(1e6), default=1.0, help="R = r·I (rad⁻²)")
    p.add_argument("--postures", choices=("home", "random"), default="home", help="start-posture family")
    p.add_argument("--task", choices=("position", "pose"), default="position",
                   help="position: the paper's 3-D task on θ1..6; pose: 6-D [x; rotation] on θ1..7 (visual servo)")
    p.add_argument("--learning-rate", type=bounded_float(0.0, 1.0, open_low=True), default=0.5,
                   help="η: the fraction of the way to each least-squares fit, in (0, 1]")
    p.add_argument("--radii", type=float_list((1, 20), bounded_float(1e-4, MAX_RADIUS, unit="m")),
                   help="zone radii C_i, metres, comma-separated (default: 0.05,0.1,0.2,0.4,0.8 for "
                   "the position task; 0.02,0.05,0.1 for the pose task, whose steps are local)")
    p.add_argument("--seed", type=seed, default=0, help="random seed")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args):
    arm = PowerCube()
    grid = FuzzyGrid(zones=(args.zones,) * 3)
    jac_home = arm.position_jacobian(HOME)[1] if args.task == "position" else arm.jacobian(HOME)
    critic = FuzzyCritic.from_riccati(jac_home, grid, q=args.q, r=args.r,
                                      settings={"reference": "HOME", "task": args.task})
    radii = args.radii or (POSE_RADII if args.task == "pose" else TrainingConfig.radii)
    config = TrainingConfig(points=args.points, steps=args.steps, postures=args.postures, radii=radii,
                            learning_rate=args.learning_rate, seed=args.seed)
    check_resources(critic, config)
    plant = (ArmPlant if args.task == "position" else PosePlant)(
        arm, grid.lower, grid.upper, config.postures, config.pool, config.max_step, np.random.default_rng(config.seed))
    with tqdm(total=config.planned_transitions, unit="tr", unit_scale=True, desc="SNAC", disable=None) as bar:
        def progress(done, planned, text):
            bar.total = planned
            bar.update(done - bar.n)
            bar.set_postfix_str(text)
        summary = train(critic, plant, config, progress)
    critic.save(args.out)
    result = {"out": str(args.out), "rules": grid.n_rules, "task": args.task, "seed": args.seed,
              **{k: summary[k] for k in ("transitions", "seconds", "transitions_per_s")}, "passes": summary["history"]}
    args.text = (f"trained {grid.n_rules} rules on {summary['transitions']:,} transitions in "
                 f"{summary['seconds']:.1f} s ({summary['transitions_per_s']:,.0f}/s) → {args.out}")
    return result
