"""`--max-speed F` scales the joint velocity limits once (issue 17, item 2): on the virtual bus the
peak commanded joint velocity of a run whose velocity limit binds is F × the arm model's limit.

Measured at the driver: every step the chain sends (`_move_to(q, duration)`) is recorded, and a
step's commanded velocity is (q_k − q_{k−1}) / duration_k (a step starts where the one before it
ends: the loop chains from the running step's target).  The peak over the run, per joint against
the model's limit, is max_k max_j |q_k,j − q_k−1,j| / (duration_k · v_max,j).  The start is rolled
51° about the optical axis (trial 0 of seed 8, rolls drawn in ±60°): the law's angular saturation
(π/4 rad/s) asks the wrist for more than half its 60°/s, so the limit binds for the first steps.
The paper's feature set (an aliased render, far shorter than the period) at dt = 0.2 s: each step
follows the one before within 1.5 dt, so the acceleration limit lets the velocity ramp up to the bound
(a period skipped restarts the ramp from rest)."""
import numpy as np
import pytest

from rigmodel import load_arm
from vservo.cli import main

DRIVERS = {"powercube": "hal.powercube.driver.PowerCubeChain", "cia402": "hal.cia402.driver.Cia402Chain"}


def peak_velocity_fraction(monkeypatch, backend: str, max_speed: float) -> float:
    """The run's peak commanded joint velocity as a fraction of the model's limit (module doc)."""
    module, cls = DRIVERS[backend].rsplit(".", 1)
    chain = getattr(pytest.importorskip(module), cls)
    steps: list[tuple[np.ndarray, float]] = []
    original = chain._move_to

    def recording(self, q, duration):
        steps.append((np.array(q, dtype=float), float(duration)))
        return original(self, q, duration)

    monkeypatch.setattr(chain, "_move_to", recording)
    status = main(["servo", "--backend", backend, "--interface", "virtual", "--max-speed", str(max_speed),
                   "--trials", "1", "--seed", "8", "--start-offset", "0", "--start-roll", "60",
                   "--max-iter", "20", "--resolver", "pinv", "--features", "paper", "--dt", "0.2"])
    assert status in (0, 1)  # 12 iterations do not converge; a fault would have shown as 2 before any step
    vmax = load_arm("powercube").limits.max_velocity
    fractions = [float(np.max(np.abs(q - q_prev) / (duration * vmax)))
                 for (q_prev, _), (q, duration) in zip(steps, steps[1:])]
    assert len(fractions) >= 5, f"only {len(steps)} steps were sent"
    return max(fractions)


@pytest.mark.parametrize("backend", ["powercube", "cia402"])
def test_half_speed_commands_half_the_models_velocity(monkeypatch, capsys, backend):
    peak = peak_velocity_fraction(monkeypatch, backend, 0.5)
    assert peak == pytest.approx(0.5, rel=0.02), f"{backend}: peak commanded velocity {peak:.4f} × the model's limit"
