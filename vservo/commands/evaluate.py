"""`vservo evaluate`: every resolver on the same random start/goal pairs.

The JSON result records how it was made — seed, pairs, steps, posture family, critic file,
Q and R — beside the statistics per posture family and resolver ("results").  `--workers N`
and `--ray ADDRESS` run fixed chunks of pairs in worker processes (`vservo.resolution.evaluation.PairsJob`):
the results are those of the serial run, the timing `us_per_step` aside.
"""
from __future__ import annotations

import contextlib

from vservo.cli import add_json_flag
from vservo.cli_types import (
    RESOLVER_NAMES,
    HelpFormatter,
    add_robot_arguments,
    add_secondary_argument,
    bounded_int,
    choice_list,
    seed,
)
from vservo.parallel import add_scaleout_flags

#: `vservo.resolution.postures.FAMILIES`, here so that the parser needs no numpy (tests check the two agree).
FAMILIES = ("home", "random")
FIELDS = ("within_0.5mm", "median_mm", "p99_mm", "max_mm", "limit_violations", "diverged", "us_per_step")
MAX_PAIRS = 100_000
MAX_STEPS = 1_000


def register(sub):
    p = sub.add_parser("evaluate", help="statistics of every resolver over random start/goal pairs in the cube",
                       formatter_class=HelpFormatter, description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=bounded_int(1, MAX_PAIRS), default=1000, help="start/goal pairs per family")
    p.add_argument("--steps", type=bounded_int(1, MAX_STEPS), default=10, help="resolver steps per pair")
    p.add_argument("--seed", type=seed, default=0, help="random seed of the pairs")
    p.add_argument("--critic", metavar="F.npz", help="critic file (default: the shipped position critic)")
    p.add_argument("--postures", choices=FAMILIES + ("both",), default="home",
                   help="start postures: reached from home, drawn at random within limits, or both")
    p.add_argument("--resolvers", type=choice_list(RESOLVER_NAMES), default=RESOLVER_NAMES,
                   help="comma-separated subset, each once")
    add_secondary_argument(p)
    add_robot_arguments(p)
    add_scaleout_flags(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def critic_file(critic, resolvers, arm):
    """The critic evaluated (and whose Q the LQR reference takes): --critic, else the arm's shipped one
    (`vservo.resolution.resolver.default_critic_path`: a ValueError naming how to train one when there is none
    and the critic is among `resolvers`; if it is not, the PowerCube's, for its Q alone)."""
    from vservo.resolution.resolver import DEFAULT_CRITIC, default_critic_path, shipped_critic
    if critic:
        return shipped_critic(critic)
    try:
        return default_critic_path(arm)
    except ValueError:
        if "critic" in resolvers:
            raise
        return DEFAULT_CRITIC


class _Bars:
    """One tqdm bar per family/resolver block on stderr, advanced per finished chunk (chunks finish in order)."""

    def __init__(self, pairs: int):
        from tqdm import tqdm
        self.tqdm, self.pairs, self.block, self.bar = tqdm, pairs, None, None

    def __call__(self, family: str, name: str, done: int) -> None:
        if (family, name) != self.block:
            self.close()
            self.block = (family, name)
            self.bar = self.tqdm(total=self.pairs, desc=f"{family}/{name}", unit="pair", disable=None)
        self.bar.update(done)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def run(args):
    import numpy as np

    from vservo.commands.arm_option import arm_keyword, arm_summary, load_robot
    from vservo.parallel import open_executor
    from vservo.resolution.evaluation import build_job, evaluate_job

    arm = load_robot(args)
    critic_path = critic_file(args.critic, args.resolvers, arm)
    job, critic = build_job(critic_path, args.postures, args.pairs, args.steps, args.seed, args.resolvers,
                            secondary=args.secondary, **arm_keyword(arm, build_job))
    with contextlib.closing(_Bars(args.pairs)) as bars, open_executor(args.workers, args.ray) as executor:
        results = evaluate_job(job, executor, progress=bars)
    lines = []
    for family, block in results.items():
        lines.append(f"{arm.name} ({arm.n} joints): {args.pairs} pairs, {args.steps} steps, {family} postures, seed {args.seed}, "
                     f"secondary {args.secondary} (critic {critic_path}, Q = {job.q_weight:g}·I, "
                     f"R = {float(critic.r[0]):g}·I):")
        lines.append(f"  {'resolver':<8}" + "".join(f"{f:>18}" for f in FIELDS))
        for name, r in block.items():
            lines.append(f"  {name:<8}" + "".join(f"{r[f]:>18.4g}" for f in FIELDS))
    args.text = "\n".join(lines)
    return {**arm_summary(arm), "seed": args.seed, "pairs": args.pairs, "steps": args.steps, "postures": args.postures,
            "secondary": args.secondary,
            "critic": str(critic_path), "Q": critic.Q.tolist(), "R": np.diag(critic.r).tolist(),
            "results": results}
