"""Bench section "fuzz": no resolver turns bad input into a joint command, whatever the compile order.

Each resolver (the shipped position and pose critics, pinv, DLS, LQR) is called on seeded
fuzzed inputs (`fuzz_cases`): sane steps at sane postures, steps up to 1e308, NaN/±inf in
the step or the posture, postures past the limits (within and beyond
`vservo.resolution.kernels.POSTURE_TOLERANCE`), postures exactly at the limits, subnormals.  Every call
must either raise ValueError or return a finite dq with lower ≤ q + dq ≤ upper exactly; a
non-finite input must always be refused.  The calls run in fresh processes (`python -m
vservo.bench.fuzz`), one per compile order (which resolver's kernel numba compiles first),
each cold (an empty NUMBA_CACHE_DIR) and then warm (the same directory again): the compiled
code, hence the checks, may depend on both.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

NAMES = ("critic", "critic_pose", "pinv", "dls", "lqr")
ORDERS = tuple(NAMES[i:] + NAMES[:i] for i in range(len(NAMES)))  # each resolver compiled first once
ROOT = Path(__file__).resolve().parents[2]


def make(name: str):
    from vservo.resolution.resolver import CriticResolver, DLSResolver, LQRResolver, PinvResolver
    return {"critic": CriticResolver.default, "critic_pose": CriticResolver.default_pose, "pinv": PinvResolver,
            "dls": DLSResolver, "lqr": LQRResolver}[name]()


def fuzz_cases(rng: np.random.Generator, n: int, lower: np.ndarray, upper: np.ndarray, dims: tuple[int, ...]):
    """n (q, e, bad) cases; bad: the input holds a non-finite value (it must be refused)."""
    from vservo.resolution.kernels import POSTURE_TOLERANCE
    special = np.array([np.nan, np.inf, -np.inf])
    for _ in range(n):
        q = rng.uniform(lower, upper)
        dim = dims[rng.integers(len(dims))]
        e = rng.normal(size=dim) * 10.0 ** rng.uniform(-9, 1)
        kind = rng.integers(10)
        if kind == 1:    # huge finite step
            e = rng.normal(size=dim) * 10.0 ** rng.uniform(2, 307)
        elif kind == 2:  # non-finite step entry
            e[rng.integers(dim)] = special[rng.integers(3)]
        elif kind == 3:  # non-finite posture entry
            q[rng.integers(len(q))] = special[rng.integers(3)]
        elif kind == 4:  # past a limit, within the tolerance
            j = rng.integers(len(q))
            q[j] = (lower[j] if rng.random() < 0.5 else upper[j]) + rng.uniform(-1, 1) * POSTURE_TOLERANCE
        elif kind == 5:  # far past a limit
            j = rng.integers(len(q))
            past = 10.0 ** rng.uniform(-1.2, 300)
            q[j] = lower[j] - past if rng.random() < 0.5 else upper[j] + past
        elif kind == 6:  # at the limits, stepping outwards
            at = rng.random(len(q)) < 0.5
            q = np.where(at, lower, upper)
            e = rng.normal(size=dim) * 0.5
        elif kind == 7:  # subnormal and signed-zero entries
            e = rng.choice([5e-324, -5e-324, 0.0, -0.0, 1e-310], size=dim)
        bad = not (np.all(np.isfinite(q)) and np.all(np.isfinite(e)))
        yield q, e, bad


def worker(order: tuple[str, ...], calls: int, seed: int) -> dict:
    """In this process: build the resolvers in `order` (first calls compile in that order), fuzz each."""
    resolvers = {}
    for name in order:
        resolvers[name] = make(name)
        resolvers[name].solve(resolvers[name].arm.home, np.zeros(6 if name == "critic_pose" else 3))  # compile now, in this order
    out = {}
    for name in order:
        r = resolvers[name]
        lower, upper = r.arm.limits.lower, r.arm.limits.upper
        dims = (6,) if name == "critic_pose" else (3, 4) if name == "critic" else (3, 4, 6)
        stats = {"calls": 0, "returned": 0, "refused": 0, "non_finite_accepted": 0, "non_finite_command": 0,
                 "out_of_limits_command": 0, "other_errors": 0, "first_problem": None}
        rng = np.random.default_rng([seed, NAMES.index(name)])
        for q, e, bad in fuzz_cases(rng, calls, lower, upper, dims):
            stats["calls"] += 1
            try:
                dq = r.solve(q, e)
            except ValueError:
                stats["refused"] += 1
                continue
            except Exception as exc:  # noqa: BLE001 — a crash of any other kind is what is counted here
                stats["other_errors"] += 1
                stats["first_problem"] = stats["first_problem"] or f"{type(exc).__name__}: {exc}"
                continue
            stats["returned"] += 1
            target = q + dq
            problem = None
            if bad:
                stats["non_finite_accepted"] += 1
                problem = "non-finite input accepted"
            if not np.all(np.isfinite(target)):
                stats["non_finite_command"] += 1
                problem = "non-finite command"
            elif np.any(target < lower) or np.any(target > upper):
                stats["out_of_limits_command"] += 1
                problem = "command past a limit"
            if problem and stats["first_problem"] is None:
                stats["first_problem"] = f"{problem}: q={q.tolist()}, e={e.tolist()}, dq={dq.tolist()}"
        out[name] = stats
    return out


def _spawn(order, calls: int, seed: int, cache: str, running: set) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache,
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.Popen([sys.executable, "-m", "vservo.bench.fuzz", "--order", ",".join(order),
                             "--calls", str(calls), "--seed", str(seed)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    running.add(proc)
    try:
        out, err = proc.communicate()
    finally:
        running.discard(proc)
    if proc.returncode != 0:
        raise RuntimeError(f"fuzz worker {','.join(order)} failed ({proc.returncode}): {err.strip()[-2000:]}")
    return json.loads(out)


def fuzz_orders(orders, calls: int, seed: int = 0, jobs: int = 2) -> dict:
    """{order: {"cold": stats, "warm": stats}}: each order in a fresh process with an empty numba
    cache, then again with the cache that run left; `jobs` orders at a time.  Interrupted (Ctrl-C),
    the workers still running are killed."""
    running: set = set()

    def one(order):
        with tempfile.TemporaryDirectory(prefix="vservo-fuzz-numba-") as cache:
            return {"cold": _spawn(order, calls, seed, cache, running),
                    "warm": _spawn(order, calls, seed, cache, running)}
    pool = ThreadPoolExecutor(max_workers=jobs)
    try:
        results = list(pool.map(one, orders))
    except BaseException:
        for proc in list(running):
            proc.kill()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return {",".join(o): r for o, r in zip(orders, results)}


def unsafe(stats: dict) -> int:
    return (stats["non_finite_accepted"] + stats["non_finite_command"] + stats["out_of_limits_command"]
            + stats["other_errors"])


def run(quick: bool):
    orders, calls = (ORDERS[:2], 2_000) if quick else (ORDERS, 100_000)
    runs = fuzz_orders(orders, calls)
    totals = {name: {"calls": 0, "unsafe": 0, "refused": 0} for name in NAMES}
    for per_order in runs.values():
        for per_cache in per_order.values():
            for name, s in per_cache.items():
                totals[name]["calls"] += s["calls"]
                totals[name]["refused"] += s["refused"]
                totals[name]["unsafe"] += unsafe(s)
    safe = all(t["unsafe"] == 0 for t in totals.values())
    lines = [f"resolver fuzz: {calls:,} seeded calls per resolver per process, {len(orders)} compile orders × "
             f"(cold, warm) numba cache",
             f"  {'':<12}{'calls':>12}{'refused':>12}{'unsafe':>10}"]
    lines += [f"  {name:<12}{t['calls']:>12,}{t['refused']:>12,}{t['unsafe']:>10,}" for name, t in totals.items()]
    lines.append(f"  unsafe = non-finite input accepted, or a non-finite or out-of-limit command, or an error "
                 f"other than ValueError → {'none: met' if safe else 'FOUND: NOT met'}")
    return {"calls_per_process": calls, "orders": [",".join(o) for o in orders], "totals": totals, "runs": runs,
            "safe": safe}, "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="one fuzz worker (see the module docstring)")
    ap.add_argument("--order", required=True)
    ap.add_argument("--calls", type=int, required=True)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    print(json.dumps(worker(tuple(a.order.split(",")), a.calls, a.seed)))
