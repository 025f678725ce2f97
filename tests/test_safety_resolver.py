"""Non-finite or absurd input never becomes a joint command, in any resolver, whatever numba compiled first."""
import numpy as np
import pytest

from rigmodel import load_arm
from rigmodel.kinematics import HOME
from vservo.bench import fuzz
from vservo.resolution import kernels
from vservo.resolution.resolver import CriticResolver, DLSResolver, LQRResolver, PinvResolver

ARM = load_arm("powercube")
LO, HI = ARM.limits.lower, ARM.limits.upper
RESOLVERS = {"critic": CriticResolver.default, "critic_pose": CriticResolver.default_pose, "pinv": PinvResolver,
             "dls": DLSResolver, "lqr": LQRResolver}


def step(name, scale=0.01):
    return np.array([1.0, -0.5, 0.3, 0.2, -0.1, 0.4])[:6 if name == "critic_pose" else 3] * scale


@pytest.fixture(scope="module")
def resolvers():
    return {name: make() for name, make in RESOLVERS.items()}


@pytest.mark.parametrize("name", RESOLVERS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_step_or_posture_is_a_value_error(resolvers, name, bad):
    r = resolvers[name]
    e = step(name)
    e[1] = bad
    with pytest.raises(ValueError, match=r"step e entry 1 is not finite"):
        r.solve(HOME, e)
    q = HOME.copy()
    q[4] = bad
    with pytest.raises(ValueError, match=r"posture q entry 4 is not finite"):
        r.solve(q, step(name))


@pytest.mark.parametrize("name", RESOLVERS)
def test_posture_far_past_a_limit_is_refused(resolvers, name):
    q = HOME.copy()
    q[2] = HI[2] + 2 * kernels.POSTURE_TOLERANCE
    with pytest.raises(ValueError, match=r"posture joint 3 .* outside its limits"):
        resolvers[name].solve(q, step(name))


@pytest.mark.parametrize("name", RESOLVERS)
@pytest.mark.parametrize("scale", [1e3, 1e150, 1e307])
def test_huge_finite_steps_are_capped_within_the_limits(resolvers, name, scale):
    r = resolvers[name]
    dq = r.solve(HOME, step(name, scale))
    assert np.all(np.isfinite(dq)) and np.abs(dq).max() <= r.max_step
    assert np.all(HOME + dq >= LO) and np.all(HOME + dq <= HI)


def test_a_capped_step_keeps_its_direction():
    """Scaling e down to MAX_STEP_NORM does not change the pre-cap direction: same dq as a step just at the cap."""
    r = PinvResolver()
    e = np.array([3.0, -4.0, 12.0])  # norm 13 > 10
    np.testing.assert_allclose(r.solve(HOME, e * 1e200), r.solve(HOME, e * (kernels.MAX_STEP_NORM / 13.0)))


@pytest.mark.parametrize("name", RESOLVERS)
def test_posture_read_slightly_past_a_limit_is_brought_back_exactly(resolvers, name):
    r = resolvers[name]
    q = HOME.copy()
    q[1] = HI[1] + 0.5 * kernels.POSTURE_TOLERANCE  # an encoder overshoot
    for e in (step(name), -step(name), 0 * step(name)):
        target = q + r.solve(q, e)
        assert np.all(target >= LO) and np.all(target <= HI)


def test_clamp_is_exact_in_floating_point():
    """q + (limit − q) can round past the limit; the command must not (hal refuses it exactly)."""
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, 2_000)
    lo = LO[1]
    inexact = q[q + (lo - q) < lo]
    assert inexact.size > 100  # a fifth of them, with this arm's −115° limit
    arm = PinvResolver()._arm
    for qi in inexact[:100]:
        posture = HOME.copy()
        posture[1] = qi
        dq = np.zeros(7)
        dq[1] = -10.0
        kernels._into_limits(posture, dq, arm)
        assert posture[1] + dq[1] >= lo and posture[1] + np.nextafter(dq[1], -np.inf) < lo  # on it, not inside


def test_every_compile_order_cold_and_warm_refuses_bad_input():
    """Fresh processes (empty NUMBA_CACHE_DIR, then the same again), critic compiled first and pinv first:
    a seeded fuzz of each resolver finds no accepted non-finite input, no non-finite or out-of-limit
    command and no error other than ValueError."""
    orders = (fuzz.ORDERS[0], fuzz.ORDERS[2])
    assert orders[0][0] == "critic" and orders[1][0] == "pinv"
    runs = fuzz.fuzz_orders(orders, calls=400, seed=7)
    for order, per_cache in runs.items():
        for cache, per_resolver in per_cache.items():
            assert set(per_resolver) == set(fuzz.NAMES)
            for name, stats in per_resolver.items():
                assert fuzz.unsafe(stats) == 0, (order, cache, name, stats["first_problem"])
                assert stats["refused"] > 50 and stats["returned"] > 200, (order, cache, name)
