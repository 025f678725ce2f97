"""`vservo evaluate`: every resolver on the same random start/goal pairs.

The JSON result records how it was made — seed, pairs, steps, posture family, critic file,
Q and R — beside the statistics per posture family and resolver ("results").
"""
from __future__ import annotations

import numpy as np
from tqdm import tqdm

from rigmodel.kinematics import PowerCube
from vservo.cli import add_json_flag
from vservo.cli_types import HelpFormatter, bounded_int, seed
from vservo.critic import PAPER_REGION, FuzzyCritic
from vservo.evaluation import evaluate_pairs
from vservo.postures import FAMILIES, sample_pairs
from vservo.resolver import DEFAULT_CRITIC, RESOLVERS, make_resolver

FIELDS = ("within_0.5mm", "median_mm", "p99_mm", "max_mm", "limit_violations", "diverged", "us_per_step")
MAX_PAIRS = 100_000
MAX_STEPS = 1_000


def _resolver_names(text: str) -> tuple[str, ...]:
    import argparse
    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    unknown = [n for n in names if n not in RESOLVERS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"{text!r}: choose a comma-separated subset of {', '.join(RESOLVERS)}")
    return names


def register(sub):
    p = sub.add_parser("evaluate", help="statistics of every resolver over random start/goal pairs in the cube",
                       formatter_class=HelpFormatter, description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=bounded_int(1, MAX_PAIRS), default=1000, help="start/goal pairs per family")
    p.add_argument("--steps", type=bounded_int(1, MAX_STEPS), default=10, help="resolver steps per pair")
    p.add_argument("--seed", type=seed, default=0, help="random seed of the pairs")
    p.add_argument("--critic", metavar="F.npz", help="critic file (default: the shipped position critic)")
    p.add_argument("--postures", choices=FAMILIES + ("both",), default="home",
                   help="start postures: reached from home, drawn at random within limits, or both")
    p.add_argument("--resolvers", type=_resolver_names, default=tuple(RESOLVERS), help="comma-separated subset")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args):
    arm = PowerCube()
    critic_path = args.critic or DEFAULT_CRITIC
    critic = FuzzyCritic.load(critic_path)
    if critic.Q.shape[0] != 3:
        raise ValueError(f"--critic {critic_path}: a {critic.Q.shape[0]}-D (pose) critic; evaluate runs the "
                         "positioning task and needs a 3-D (position) critic")
    q_weight = float(critic.Q[0, 0])
    resolvers = {name: make_resolver(name, critic_path, q_weight=q_weight) for name in args.resolvers}
    families = FAMILIES if args.postures == "both" else (args.postures,)
    rng = np.random.default_rng(args.seed)
    results, lines = {}, []
    for family in families:
        q0, goals = sample_pairs(arm, rng, args.pairs, family, *PAPER_REGION)
        block = {}
        for name, resolver in resolvers.items():
            with tqdm(total=args.pairs, desc=f"{family}/{name}", unit="pair", disable=None) as bar:
                block[name] = evaluate_pairs(resolver, q0, goals, args.steps, progress=lambda i: bar.update(i - bar.n))
        results[family] = block
        lines.append(f"{args.pairs} pairs, {args.steps} steps, {family} postures, seed {args.seed} "
                     f"(critic {critic_path}, Q = {q_weight:g}·I, R = {float(critic.r[0]):g}·I):")
        lines.append(f"  {'resolver':<8}" + "".join(f"{f:>18}" for f in FIELDS))
        for name, r in block.items():
            lines.append(f"  {name:<8}" + "".join(f"{r[f]:>18.4g}" for f in FIELDS))
    args.text = "\n".join(lines)
    return {"seed": args.seed, "pairs": args.pairs, "steps": args.steps, "postures": args.postures,
            "critic": str(critic_path), "Q": critic.Q.tolist(), "R": np.diag(critic.r).tolist(),
            "results": results}
