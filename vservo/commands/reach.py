"""`vservo reach`: one start → goal run (the paper's Fig. 2/3 experiment).

The parser needs no numpy: the kinematics and resolvers are imported when the command runs."""
from __future__ import annotations

from vservo.cli import add_json_flag
from vservo.cli_types import (
    PLOT_SUFFIXES,
    RESOLVER_NAMES,
    HelpFormatter,
    add_force_flag,
    add_robot_arguments,
    add_secondary_argument,
    bounded_int,
    output_path,
    vector3,
)

MAX_STEPS = 10_000
#: m: a point farther than this from the base is beyond any arm of this size (it reaches ~1.25 m)
MAX_COORDINATE = 5.0
_point = vector3(MAX_COORDINATE)


def register(sub):
    p = sub.add_parser("reach", help="move the flange from a start to a goal point, printing the error per step",
                       formatter_class=HelpFormatter, description=__doc__.splitlines()[0])
    p.add_argument("--start", type=_point, default="0.3,-0.15,0.1", metavar="X,Y,Z",
                   help="start flange position, m (reached from the home posture); default 0.3,-0.15,0.1")
    p.add_argument("--goal", type=_point, default="0.4,0.1,0.2", metavar="X,Y,Z",
                   help="goal flange position, m; default (the paper's) 0.4,0.1,0.2")
    p.add_argument("--steps", type=bounded_int(1, MAX_STEPS), default=10, help="resolver steps")
    p.add_argument("--resolver", choices=RESOLVER_NAMES, default="critic", help="joint resolver")
    p.add_argument("--critic", metavar="F.npz", help="critic file (default: the shipped position critic)")
    add_secondary_argument(p)
    p.add_argument("--plot", type=output_path(PLOT_SUFFIXES), metavar="F.png",
                   help="write the flange path, error, Δθ and θ per step to this image (.png, .pdf, .svg, …)")
    add_robot_arguments(p)
    add_force_flag(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args):
    from vservo.commands.arm_option import arm_keyword, arm_summary, load_robot
    from vservo.resolution.evaluation import run_to_goal
    from vservo.resolution.postures import reach_from
    from vservo.resolution.resolver import make_resolver

    arm = load_robot(args)
    resolver = make_resolver(args.resolver, args.critic, secondary=args.secondary, **arm_keyword(arm, make_resolver))
    q0, ok = reach_from(resolver.arm, args.start[None], arm.home)  # the model the resolver steps on
    if not ok[0]:
        raise ValueError(f"start {args.start.tolist()} is not reachable from the home posture of {arm.name}")
    run_ = run_to_goal(resolver, q0[0], args.goal, args.steps)
    rows = [{"step": k, "error_mm": float(err * 1e3), "x": run_.x[k].tolist(), "q": run_.q[k].tolist()}
            for k, err in enumerate(run_.error)]
    if args.plot:
        from vservo.outputs.plots import plot_reach
        plot_reach(run_, args.goal, args.plot, title=f"{args.resolver}: {args.start.tolist()} → {args.goal.tolist()}")
    secondary = "" if args.secondary == "none" else f", secondary {args.secondary}"
    args.text = "\n".join([f"{args.resolver}{secondary} on {arm.name} ({arm.n} joints): start {args.start.tolist()} "
                           f"→ goal {args.goal.tolist()}",
                           *(f"  step {r['step']:2d}  error {r['error_mm']:10.4f} mm" for r in rows),
                           f"  limit violations (clamped): {run_.violations}"])
    return {**arm_summary(arm), "resolver": args.resolver, "secondary": args.secondary, "start": args.start,
            "goal": args.goal, "steps": rows,
            "final_error_mm": rows[-1]["error_mm"], "limit_violations": run_.violations}
