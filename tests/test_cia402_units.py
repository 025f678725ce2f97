"""Drive units, 0x60C2 period encoding and the error code tables of the CiA 402 backend."""
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hal.cia402.codes import describe_code, register_for, register_names
from hal.cia402.driver import interpolation_period
from hal.cia402.units import INT32_MAX, DriveUnits, counts_per_radian


def test_counts_per_radian_from_the_factor_group():
    # 65536 increments per motor turn, 100 motor turns per joint turn: 6 553 600 per 2π
    assert counts_per_radian(65536, 1, 100, 1) == pytest.approx(6_553_600 / (2 * math.pi), rel=1e-15)
    # milli-degrees: 360 000 increments per joint turn through a 1:1 gear
    assert counts_per_radian(360_000, 1, 1, 1) * math.radians(1.0) == pytest.approx(1000.0, rel=1e-12)
    assert counts_per_radian(4096, 2, 3, 4) == pytest.approx(4096 / 2 * 3 / 4 / (2 * math.pi), rel=1e-15)
    with pytest.raises(ValueError, match="0x608F/0x6091"):
        counts_per_radian(4096, 0, 1, 1)


@given(st.lists(st.integers(-2**31, 2**31 - 1), min_size=1, max_size=7),
       st.floats(1.0, 1e7, allow_nan=False))
def test_counts_round_trip_exactly(counts, cpr):
    units = DriveUnits(np.full(len(counts), cpr))
    assert units.to_counts(units.to_radians(counts)).tolist() == counts


@given(st.lists(st.floats(-math.pi, math.pi), min_size=1, max_size=7), st.floats(10.0, 1e7))
def test_radians_round_trip_within_half_an_increment(q, cpr):
    units = DriveUnits(np.full(len(q), cpr))
    back = units.to_radians(units.to_counts(q))
    assert np.all(np.abs(back - np.asarray(q)) <= 0.5 / cpr * (1 + 1e-9))


def test_rates_use_the_same_factor():
    units = DriveUnits([1000.0, 2000.0])
    assert units.rate_to_counts([1.0, -0.5]).tolist() == [1000, -1000]
    assert units.to_radians(units.rate_to_counts([0.25, 0.125])).tolist() == [0.25, 0.125]


def test_positions_outside_integer32_are_refused():
    units = DriveUnits([1e9, 1.0])
    assert units.to_counts([INT32_MAX / 1e9, 0.0])[0] == INT32_MAX
    with pytest.raises(ValueError, match="joint 1.*INTEGER32"):
        units.to_counts([3.0, 0.0])
    with pytest.raises(ValueError, match="positive"):
        DriveUnits([1.0, 0.0])


@pytest.mark.parametrize("duration, expected", [(0.1, (100, -3)), (0.02, (200, -4)), (0.3, (30, -2)),
                                                (0.0123, (123, -4)), (1.0, (100, -2)), (0.001, (100, -5)),
                                                (0.1234, (124, -3))])
def test_interpolation_period_is_the_shortest_representable_at_least_the_duration(duration, expected):
    value, index = interpolation_period(duration)
    assert (value, index) == expected
    assert value * 10.0 ** index >= duration - 1e-12 and value <= 255


def test_interpolation_period_too_long():
    with pytest.raises(ValueError, match="0x60C2"):
        interpolation_period(30000.0)


@pytest.mark.parametrize("code, text", [
    (0x0000, "error reset or no error"), (0x2310, "continuous over-current"), (0x3210, "DC link over-voltage"),
    (0x4310, "excess temperature, drive"), (0x8110, "CAN overrun (objects lost)"),
    (0x8130, "life guard error or heartbeat error"), (0x8611, "following error"), (0x8612, "reference limit"),
    (0x5000, "device hardware"),
    # unknown sub-codes fall back to their class
    (0x2311, "continuous over-current"), (0x2399, "current, device output side"), (0x6789, "device software"),
    (0xFF42, "device specific"),
])
def test_describe_code(code, text):
    assert describe_code(code) == f"0x{code:04X} {text}"


def test_error_register_of_a_code_and_its_names():
    assert register_for(0x2310) == 0b11 and register_names(0b11) == ("generic", "current")
    assert register_for(0x3120) == 0b101
    assert register_for(0x4210) == 0b1001
    assert register_for(0x8130) == 0b10001 and register_names(0b10001) == ("generic", "communication")
    assert register_for(0x8611) == 0b100001 and "device profile" in register_names(0b100001)
    assert register_for(0xFF01) == 0b10000001
    assert register_for(0x1000) == 1 and register_for(0x0000) == 0
