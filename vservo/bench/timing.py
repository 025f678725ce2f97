"""Interleaved micro-benchmark timing: medians and ratios of several callables."""
from __future__ import annotations

import time
from collections.abc import Callable


def compare(contenders: dict[str, Callable[[], object]], *, reference: str | None = None,
            rounds: int = 30, number: int = 200) -> dict[str, dict[str, float]]:
    """Time each callable in `rounds` interleaved blocks of `number` calls.

    Returns {name: {"median_us": per-call median over blocks, "ratio": median / reference median}}.
    The reference defaults to the first contender.
    """
    names = list(contenders)
    reference = reference or names[0]
    samples: dict[str, list[float]] = {n: [] for n in names}
    for fn in contenders.values():  # warm-up
        for _ in range(max(1, number // 10)):
            fn()
    clock = time.perf_counter
    for r in range(rounds):
        order = names if r % 2 == 0 else names[::-1]
        for name in order:
            fn = contenders[name]
            t0 = clock()
            for _ in range(number):
                fn()
            samples[name].append((clock() - t0) / number * 1e6)
    medians = {n: sorted(s)[len(s) // 2] for n, s in samples.items()}
    ref = medians[reference]
    return {n: {"median_us": m, "ratio": m / ref} for n, m in medians.items()}


def format_table(title: str, rows: dict[str, dict[str, float]], reference: str) -> str:
    lines = [title, f"  {'':<24}{'median µs':>12}  {'ratio to ' + reference:>28}"]
    for name, r in rows.items():
        lines.append(f"  {name:<24}{r['median_us']:>12.2f}  {r['ratio']:>28.2f}")
    return "\n".join(lines)
