"""`vservo train`: SNAC-train the T-S fuzzy critic (paper section III) and save it.

The default is the posture-aware critic (premises θ2..θ6 on the PowerCube, the joints that shape the
Jacobian on the arm --robot names: `vservo.resolution.critic.premise_joints`; consequents in the shoulder
frame): its rules start at eq. (10) at their own postures, are Riccati-fitted over the postures an arm takes,
then SNAC refines them, each fit safeguarded on a validation set.  With `--task pose` (the visual
servo's 6-D step) the fit postures and the SNAC starts are the pose envelope's (`vservo.resolution.postures`:
home-reached poses with small and large rotations).  `--premises position` trains the paper's critic
(fuzzified on the flange position, every rule starting at home's eq. (10)).

Everything is checked before the training starts — the flags by meaning, the output file
(its folder must exist; an existing file needs --force) and the memory the fit will need —
so a bad input fails at once, not after the training.  Ctrl-C stops it with one line and
writes nothing (SIGTERM too, status 143; the worker processes are ended).

The first run after installing (or after an update of the kernels) compiles the training kernels
with numba, half a minute to a few minutes, and says so; the compiled code is cached.  With -v each phase is
logged; on a terminal the Riccati fit and SNAC each have a progress bar.  The parser imports
no numpy (its bounds are copied here, tests check they agree): the training is imported by `run`.
"""
from __future__ import annotations

import logging

from vservo.cli import add_json_flag
from vservo.cli_types import (
    HelpFormatter,
    add_force_flag,
    add_robot_arguments,
    bounded_float,
    bounded_int,
    choice_list,
    float_list,
    output_path,
    positive_float,
    seed,
)
from vservo.parallel import add_scaleout_flags

logger = logging.getLogger(__name__)

MAX_ZONES = 40
#: The most --zones counts the parser takes (an arm's premise count is checked against its model when it runs).
MAX_PREMISES = 16
#: Copies for the parser's help (tests check them against their sources): `vservo.resolution.postures.TRAINING_FAMILIES`,
#: `vservo.resolution.critic.POSTURE_ZONES` (the PowerCube's), `vservo.resolution.snac.MAX_POINTS` / `MAX_STEPS` /
#: `MAX_RADIUS`.
TRAINING_FAMILIES = ("home", "random", "mixed", "envelope")
POSTURE_ZONES = (5, 7, 7, 7, 5)
MAX_POINTS, MAX_STEPS, MAX_RADIUS = 10_000_000, 1_000, 5.0
#: Copies of `vservo.resolution.critic.COSTATE_OBJECTIVES` and `vservo.resolution.costate.COSTATE_TRAINING`'s points.
COSTATE_OBJECTIVES = ("limits", "manipulability", "posture")
COSTATE_POINTS = 20_000

#: The visual servo's pose steps are local: zones up to 10 cm (and 0.2 rad, see PosePlant).
POSE_RADII = (0.02, 0.05, 0.1)
#: Q = q·I by premises: the paper's critic keeps this project's q = 10 (the paper used 1); the posture
#: critic is near dead-beat (q = 1000: 10 steps reach 0.5 mm from anywhere in the workspace).
DEFAULT_Q = {"position": 10.0, "posture": 1000.0}
MAX_FIT_POSTURES = 1_000_000
#: Zones per premise joint of the pose task's posture critic (its envelope is narrower than the
#: positioning task's workspace; measured: 99/100 wide 6-DOF servo starts at pinv's median iterations,
#: and 7 zones each servoed no better).
POSE_ZONES = (5, 5, 5, 5, 5)


def operating_box(arm, family: str, grow: float = 0.0):
    """Where the family's tips are (lower, upper corners, m): the pose envelope's box, or the arm's operating
    region (`vservo.resolution.postures.operating_region`: the paper's for the PowerCube) grown by `grow` m."""
    from vservo.resolution.postures import envelope_box, operating_region
    if family == "envelope":
        return envelope_box(arm)
    lower, upper = operating_region(arm)
    return lower - grow, upper + grow


def default_family(premises: str, task: str) -> str:
    """The start-posture family: home-reached for the paper's critic; for a posture critic, mixed
    (positioning) or the pose envelope (pose task: home-reached poses with small and large rotations)."""
    if premises == "position":
        return "home"
    return "envelope" if task == "pose" else "mixed"


def register(sub):
    p = sub.add_parser("train", help="train the fuzzy critic by SNAC (Riccati start) and save it as .npz",
                       formatter_class=HelpFormatter, description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=output_path((".npz",)), metavar="F.npz",
                   help="output critic file (its folder must exist)")
    add_force_flag(p)
    p.add_argument("--premises", choices=("posture", "position"), default="posture",
                   help="posture: fuzzified on θ2..θ6, Riccati-fitted start (default); position: the paper's "
                        "critic, fuzzified on the flange position, Riccati start at home (fidelity runs)")
    p.add_argument("--points", type=bounded_int(1, MAX_POINTS), default=500_000,
                   help="operating points N_D over all zones")
    p.add_argument("--steps", type=bounded_int(1, MAX_STEPS), default=50, help="steps N from each point")
    p.add_argument("--zones", type=float_list((1, MAX_PREMISES), bounded_int(2, MAX_ZONES)),
                   help=f"fuzzy zones: one count per axis of x, y, z (position premises, default 5) or per premise "
                        f"joint, θ2..θ6 on the PowerCube (posture premises, default {','.join(map(str, POSTURE_ZONES))}, "
                        f"for the pose task {','.join(map(str, POSE_ZONES))}; another arm's from its model); one "
                        "number is used for every axis")
    p.add_argument("--q", type=positive_float(1e6), help="Q = q·I (metres⁻²; default 1000 for posture premises, "
                   "10 for position premises; the paper used 1)")
    p.add_argument("--r", type=positive_float(1e6), default=1.0, help="R = r·I (rad⁻²)")
    p.add_argument("--postures", choices=TRAINING_FAMILIES,
                   help="start-posture family (default: mixed for posture premises, envelope for them on the pose "
                        "task, home for position premises)")
    p.add_argument("--fit-postures", type=bounded_int(1, MAX_FIT_POSTURES), default=80_000,
                   help="postures a posture critic's Riccati start is fitted on: mixed ones (¾ random, ¼ "
                        "home-reached), for the pose task the envelope's")
    p.add_argument("--validation", type=bounded_int(0, 1_000_000), default=1_000,
                   help="start/goal pairs per zone that safeguard each SNAC fit (a fit that raises their cost is "
                        "shortened or dropped); 0: the paper's plain SNAC")
    p.add_argument("--task", choices=("position", "pose"), default="position",
                   help="position: the paper's 3-D task on θ1..6; pose: 6-D [x; rotation] on θ1..7 (visual servo)")
    p.add_argument("--learning-rate", type=bounded_float(0.0, 1.0, open_low=True), default=0.5,
                   help="η: the fraction of the way to each least-squares fit, in (0, 1]")
    p.add_argument("--radii", type=float_list((1, 20), bounded_float(1e-4, MAX_RADIUS, unit="m")),
                   help="zone radii C_i, metres, comma-separated (default: 0.05,0.1,0.2,0.4,0.8 for "
                   "the position task; 0.02,0.05,0.1 for the pose task, whose steps are local)")
    p.add_argument("--secondary", type=choice_list(COSTATE_OBJECTIVES), metavar="OBJ[,OBJ…]",
                   help="also train the critic's costate of each secondary objective (the posture term c·h of its "
                        f"cost: {', '.join(COSTATE_OBJECTIVES)}), Riccati start then SNAC with the task critic fixed; "
                        "`servo/reach/evaluate --secondary OBJ` then use it (posture premises only)")
    p.add_argument("--start", metavar="F.npz",
                   help="begin from this critic file (a posture critic of the arm): its task critic is kept as it is "
                        "and only the --secondary costates are trained")
    p.add_argument("--costate-points", type=bounded_int(1, MAX_POINTS), default=COSTATE_POINTS,
                   help="start/goal pairs each costate's SNAC runs (per pass)")
    p.add_argument("--seed", type=seed, default=0, help="random seed")
    add_robot_arguments(p)
    add_scaleout_flags(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def build_critic(arm, premises: str, task: str, zones, q: float, r: float, fit_postures: int,
                 seed_: int, family: str = "mixed", progress=None):
    """The untrained critic and what its start reports: the paper's (every W_i eq. (10)'s at home) or a
    posture critic whose knots sit at the quantiles of the fit postures, whose rules start at eq. (10)
    at their own postures and are then Riccati-fitted over those postures (`fit_riccati`).  The fit
    postures are the pose envelope's when `family` is "envelope", else the mixed family's over the
    operating region grown by 0.1 m.  `progress(done, total, text)` follows the posture critic's
    start: 1 step for the postures, 1 for the rules' nodes, then each iteration of the fit's
    least squares (`vservo.resolution.sparse_fit.reporting`)."""
    import numpy as np

    from vservo.resolution.critic import FuzzyCritic, FuzzyGrid, PostureGrid, premise_joints, premise_zones
    from vservo.resolution.postures import sample_postures
    from vservo.resolution.sparse_fit import reporting

    if premises == "position":
        grid = FuzzyGrid(*operating_box(arm, "home"), zones=tuple(zones or (5,)))
        jac_home = arm.position_jacobian(arm.home)[1] if task == "position" else arm.jacobian(arm.home)
        return FuzzyCritic.from_riccati(jac_home, grid, q=q, r=r, settings={"reference": "HOME", "task": task}), {}
    report = progress or (lambda done, total, text: None)
    zones = tuple(zones or premise_zones(arm, task))
    rng = np.random.default_rng([seed_, 1])
    fit_family = "envelope" if family == "envelope" else "mixed"
    logger.info("Riccati start: drawing %d %s postures", fit_postures, fit_family)
    report(0, None, f"drawing {fit_postures:,} postures")
    postures = sample_postures(arm, rng, fit_postures, fit_family, *operating_box(arm, fit_family, grow=0.1))
    report(1, None, "rule nodes")
    grid = PostureGrid.from_postures(postures, arm.limits.lower, arm.limits.upper, zones, joints=premise_joints(arm))
    critic = FuzzyCritic.from_riccati_nodes(arm, grid, task, q=q, r=r)
    logger.info("Riccati start: fitting %d rules over %d postures", grid.n_rules, fit_postures)
    report(2, None, "least squares")
    with reporting(lambda done, total: report(2 + done, 2 + total, "least squares")):
        residual = critic.fit_riccati(arm, postures)
    critic.settings["riccati_fit"] = {"postures": fit_postures, "family": fit_family, "relative_residual": residual}
    return critic, {"riccati_fit_residual": residual}


def premise_counts(arm, premises: str) -> tuple[int, str]:
    """How many --zones counts `premises` take on `arm`, and what they stand for: x, y, z (position premises),
    or the joints `vservo.resolution.critic.premise_joints` chooses (θ2..θ6 on the PowerCube), whose shoulder
    frame is checked first (`check_shoulder_frame`: a ValueError before any work)."""
    from vservo.resolution.critic import check_shoulder_frame, premise_joints
    if premises == "position":
        return 3, "x, y, z"
    check_shoulder_frame(arm)
    joints = premise_joints(arm)
    return len(joints), f"θ{joints[0] + 1}..θ{joints[-1] + 1}"


def _bar_progress(bar):
    """A `progress(done, total, text)` that moves a tqdm bar (a total of None leaves the bar's total)."""
    def progress(done, total, text):
        if total is not None:
            bar.total = total
        bar.set_postfix_str(text, refresh=False)
        bar.update(done - bar.n)
    return progress


def run(args):
    import numpy as np
    from tqdm import tqdm

    from vservo.commands.arm_option import arm_summary, load_robot
    from vservo.parallel import open_executor
    from vservo.resolution.resolver import default_step
    from vservo.resolution.snac import TrainingConfig, announce_compile, check_resources, train

    arm = load_robot(args)
    if args.secondary and args.premises == "position" and not args.start:
        raise ValueError("--secondary: only a posture critic holds a costate (the paper's premises, the flange "
                         "position, cannot tell the postures of one position apart): drop --premises position")
    if args.start:
        return _train_costates(args, arm)
    counts, axes = premise_counts(arm, args.premises)
    if args.zones and len(args.zones) not in (1, counts):
        raise ValueError(f"--zones {','.join(map(str, args.zones))}: {args.premises} premises take 1 or {counts} "
                         f"counts ({axes})")
    q = args.q if args.q is not None else DEFAULT_Q[args.premises]
    radii = args.radii or (POSE_RADII if args.task == "pose" else TrainingConfig.radii)
    postures = args.postures or default_family(args.premises, args.task)
    config = TrainingConfig(points=args.points, steps=args.steps, postures=postures, radii=radii,
                            learning_rate=args.learning_rate, validation=args.validation, seed=args.seed)
    announce_compile()
    with tqdm(desc="Riccati fit", unit="step", disable=None, leave=False) as bar:
        critic, start = build_critic(arm, args.premises, args.task, args.zones, q, args.r, args.fit_postures,
                                     args.seed, postures, _bar_progress(bar))
    check_resources(critic, config)
    plant = build_plant(arm, args.task, config, np.random.default_rng(config.seed))
    logger.info("SNAC: %d transitions planned, %d worker(s)", config.planned_transitions, args.workers)
    with tqdm(total=config.planned_transitions, unit="tr", unit_scale=True, desc="SNAC", disable=None) as bar, \
            open_executor(args.workers, args.ray) as executor:
        summary = train(critic, plant, config, _bar_progress(bar), executor)
    critic.settings["robot"] = arm.name  # what `vservo.resolution.resolver.check_critic_fits` reads
    if args.premises == "posture":  # how the resolver forms its step (`vservo.resolution.critic.CRITIC_STEPS`)
        critic.settings["step"] = default_step(arm)
    costates = _costates(args, arm, critic, postures)
    critic.save(args.out)
    n_rules = critic.grid.n_rules
    result = {**arm_summary(arm), "out": str(args.out), "premises": args.premises, "rules": n_rules, "task": args.task,
              "seed": args.seed,
              "q": q, **start, **{k: summary[k] for k in ("transitions", "seconds", "transitions_per_s", "rejected_fits")},
              "passes": summary["history"], "costates": costates}
    args.text = (f"trained {n_rules} rules ({args.premises} premises, {arm.name}) on {summary['transitions']:,} transitions in "
                 f"{summary['seconds']:.1f} s ({summary['transitions_per_s']:,.0f}/s; "
                 f"{summary['rejected_fits']} fits dropped by the safeguard)" + _costate_text(costates) + f" → {args.out}")
    return result


def build_plant(arm, task: str, config, rng):
    """SNAC's plant of `task` on `arm` (`vservo.resolution.snac.ArmPlant`, `PosePlant` for the pose task): its pool
    of start postures drawn from `config.postures` over that family's box (`operating_box`)."""
    from vservo.resolution.snac import ArmPlant, PosePlant
    return (ArmPlant if task == "position" else PosePlant)(arm, *operating_box(arm, config.postures), config.postures,
                                                           config.pool, config.max_step, rng)


def _costates(args, arm, critic, family: str) -> list[dict]:
    """Train the --secondary costates of `critic` (in place, `vservo.resolution.costate.train_costate`); their
    summaries."""
    if not args.secondary:
        return []
    import numpy as np
    from tqdm import tqdm

    from vservo.resolution.costate import COSTATE_TRAINING, train_costate
    from vservo.resolution.snac import TrainingConfig

    if critic.grid.premises != "posture":
        raise ValueError("--secondary: only a posture critic holds a costate (the paper's premises, the flange "
                         "position, cannot tell the postures of one position apart)")
    config = TrainingConfig(**{**COSTATE_TRAINING, "points": args.costate_points, "postures": family,
                               "seed": args.seed})
    plant = build_plant(arm, "pose" if critic.Q.shape[0] == 6 else "position", config,
                        np.random.default_rng([args.seed, 7]))
    out = []
    for objective in args.secondary:
        with tqdm(total=config.planned_transitions, unit="tr", unit_scale=True, desc=f"{objective} costate",
                  disable=None) as bar:
            out.append(train_costate(critic, plant, objective, config, _bar_progress(bar)))
    return out


def _costate_text(costates: list[dict]) -> str:
    return "".join(f"; {c['objective']} costate on {c['transitions']:,} transitions in {c['seconds']:.1f} s "
                   f"({c['rejected_fits']} fits dropped)" for c in costates)


def _train_costates(args, arm):
    """--start FILE: the costates of --secondary added to an existing posture critic, its task critic kept."""
    from vservo.commands.arm_option import arm_summary
    from vservo.resolution.critic import FuzzyCritic
    from vservo.resolution.resolver import check_critic_fits, shipped_critic

    if not args.secondary:
        raise ValueError("--start: name the costates to train with --secondary (the task critic is kept as it is)")
    path = shipped_critic(args.start)
    critic = FuzzyCritic.load(path)
    check_critic_fits(critic, arm)
    task = "pose" if critic.Q.shape[0] == 6 else "position"
    family = args.postures or default_family(critic.grid.premises, task)
    costates = _costates(args, arm, critic, family)
    critic.save(args.out)
    args.text = f"{path}: {_costate_text(costates)[2:]} → {args.out}"
    return {**arm_summary(arm), "out": str(args.out), "start": str(path), "task": task, "seed": args.seed,
            "costates": costates}
