"""Bench section "scaleout": one `vservo evaluate` run serially, on 2 local worker processes and on a
2-CPU local Ray cluster, side by side in one process.

The evaluation is `vservo evaluate --postures random` (every resolver, 10 steps, the shipped critic;
2 000 pairs, 300 with --quick), cut into the command's fixed chunks.  All three executors are open
at once and the evaluation runs round-robin over them (1 round with --quick, 2 otherwise; the median
is reported).  Per backend: start-up (processes or cluster started, then a small warm-up job of
many small tasks, so that every worker has started, imported vservo and loaded the compiled kernels
(compiling them if numba's cache lacks them); the timed evaluations still ship their job and build
their resolvers anew in each worker), seconds per evaluation, speed-up against serial, the overhead
per task (wall time of a map of trivial tasks, divided by their number) and whether the results
equal the serial ones (every field but the timing us_per_step).
"""
from __future__ import annotations

import contextlib
import os
import statistics
import time

from vservo.parallel import RAY_MISSING, open_executor
from vservo.resolution.evaluation import build_job, evaluate_job
from vservo.resolution.resolver import DEFAULT_CRITIC, RESOLVERS

BACKENDS = {"serial": {"workers": 1}, "2 local processes": {"workers": 2},
            "Ray local, 2 CPUs": {"workers": 2, "ray_address": "local"}}
WARM_UP_CHUNK = 10  # pairs per warm-up task: many small tasks reach every worker


def _without_timing(results: dict) -> dict:
    return {f: {n: {k: v for k, v in r.items() if k != "us_per_step"} for n, r in block.items()}
            for f, block in results.items()}


def run(quick: bool):
    pairs, rounds, trivial = (300, 1, 50) if quick else (2000, 2, 200)
    job, _ = build_job(DEFAULT_CRITIC, "random", pairs, 10, 0, tuple(RESOLVERS))
    warm_up, _ = build_job(DEFAULT_CRITIC, "random", 8 * WARM_UP_CHUNK, 10, 1, tuple(RESOLVERS))
    result, executors = {}, {}
    load = os.getloadavg()[0]  # other work on the machine takes cores from the workers
    with contextlib.ExitStack() as stack:
        for name, kwargs in BACKENDS.items():
            t0 = time.perf_counter()
            try:
                ex = stack.enter_context(open_executor(**kwargs))
            except ValueError as exc:
                if str(exc) != RAY_MISSING:
                    raise
                result[name] = {"skipped": str(exc)}
                continue
            evaluate_job(warm_up, ex, chunk=WARM_UP_CHUNK)
            result[name] = {"start_s": time.perf_counter() - t0}
            executors[name] = ex
        seconds = {name: [] for name in executors}
        outcome = {}
        for _ in range(rounds):  # round-robin: a load change on the shared machine slows every backend alike
            for name, ex in executors.items():
                t0 = time.perf_counter()
                outcome[name] = evaluate_job(job, ex)
                seconds[name].append(time.perf_counter() - t0)
        for name, ex in executors.items():
            t0 = time.perf_counter()
            ex.map(abs, range(trivial))
            result[name].update(seconds=statistics.median(seconds[name]), rounds_s=seconds[name],
                                overhead_ms_per_task=1e3 * (time.perf_counter() - t0) / trivial,
                                identical=_without_timing(outcome[name]) == _without_timing(outcome["serial"]))
    for r in result.values():
        if "seconds" in r:
            r["speedup"] = result["serial"]["seconds"] / r["seconds"]
    result["machine"] = {"cpus": os.cpu_count(), "load_1min_before": load, "load_1min_after": os.getloadavg()[0]}
    lines = [f"scale-out: vservo evaluate --pairs {pairs} --postures random ({len(RESOLVERS)} resolvers, 10 steps, "
             f"{len(job.chunks())} tasks), median of {rounds} round{'s' if rounds > 1 else ''}; {os.cpu_count()} CPUs, "
             f"load average {load:.2f} before, {result['machine']['load_1min_after']:.2f} after",
             f"  {'':<20}{'start s':>10}{'evaluate s':>12}{'speed-up':>10}{'ms/task':>10}  identical"]
    for name, r in result.items():
        if name == "machine":
            continue
        if "skipped" in r:
            lines.append(f"  {name:<20}  skipped: {r['skipped']}")
            continue
        lines.append(f"  {name:<20}{r['start_s']:>10.2f}{r['seconds']:>12.2f}{r['speedup']:>10.2f}"
                     f"{r['overhead_ms_per_task']:>10.3f}  {'yes' if r['identical'] else 'NO'}")
    return result, "\n".join(lines)
