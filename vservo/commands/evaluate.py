"""`vservo evaluate`: every resolver on the same random start/goal pairs."""
from __future__ import annotations

import numpy as np
from tqdm import tqdm

from vservo.cli import add_json_flag
from vservo.critic import PAPER_REGION, FuzzyCritic
from vservo.evaluation import evaluate_pairs
from rigmodel.kinematics import PowerCube
from vservo.postures import FAMILIES, sample_pairs
from vservo.resolver import DEFAULT_CRITIC, RESOLVERS, make_resolver

FIELDS = ("within_0.5mm", "median_mm", "p99_mm", "max_mm", "limit_violations", "diverged", "us_per_step")


def register(sub):
    p = sub.add_parser("evaluate", help="statistics of every resolver over random start/goal pairs in the cube")
    p.add_argument("--pairs", type=int, default=1000)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--critic", help="critic .npz (default: the shipped one)")
    p.add_argument("--postures", choices=FAMILIES + ("both",), default="home",
                   help="start postures: reached from home, drawn at random within limits, or both")
    p.add_argument("--resolvers", default=",".join(RESOLVERS), help="comma-separated subset")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args):
    arm = PowerCube()
    names = [n.strip() for n in args.resolvers.split(",") if n.strip()]
    critic_path = args.critic or DEFAULT_CRITIC
    q_weight = float(FuzzyCritic.load(critic_path).Q[0, 0])
    resolvers = {name: make_resolver(name, critic_path, q_weight=q_weight) for name in names}
    families = FAMILIES if args.postures == "both" else (args.postures,)
    rng = np.random.default_rng(args.seed)
    result, lines = {}, []
    for family in families:
        q0, goals = sample_pairs(arm, rng, args.pairs, family, *PAPER_REGION)
        block = {}
        for name, resolver in resolvers.items():
            with tqdm(total=args.pairs, desc=f"{family}/{name}", unit="pair", disable=None) as bar:
                block[name] = evaluate_pairs(resolver, q0, goals, args.steps, progress=lambda i: bar.update(i - bar.n))
        result[family] = block
        lines.append(f"{args.pairs} pairs, {args.steps} steps, {family} postures (Q = {q_weight:g}·I, R = I):")
        lines.append(f"  {'resolver':<8}" + "".join(f"{f:>18}" for f in FIELDS))
        for name, r in block.items():
            lines.append(f"  {name:<8}" + "".join(f"{r[f]:>18.4g}" for f in FIELDS))
    args.text = "\n".join(lines)
    return result[families[0]] if len(families) == 1 else result
