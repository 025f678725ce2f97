"""Side-by-side benchmarks (`vservo bench`).

Every comparison runs its contenders interleaved in one process (round-robin
blocks), so that a noisy shared machine slows them alike; results are medians
and ratios, never absolute bounds.
"""
