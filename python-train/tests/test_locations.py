"""The pass-location rule: deterministic, a proper subset, different per pass."""

import pytest

from nqr_train import locations


def test_pass_locations_are_deterministic_sorted_and_distinct():
    a = locations.pass_locations(0, 96, 22)
    assert a == locations.pass_locations(0, 96, 22)
    assert a == sorted(set(a)) and len(a) == 22 and all(0 <= i < 96 for i in a)
    assert a != locations.pass_locations(1, 96, 22)
    assert a != locations.pass_locations(0, 96, 22, seed=1)


def test_pass_locations_pin_the_documented_rule():
    # Golden values shared with crates/nqr-core/src/locations.rs.
    assert locations.splitmix64(0) == (0x9E3779B97F4A7C15, 0xE220A8397B1DCDAF)
    assert locations.pass_locations(0, 96, 22) == [3, 5, 7, 8, 11, 14, 19, 24, 29, 32, 38, 41, 42, 43, 45, 52, 54, 61,
                                                   63, 67, 68, 92]  # fmt: skip
    assert locations.pass_locations(3, 10, 4, seed=7) == [0, 3, 7, 8]


def test_every_cell_is_used_over_many_passes():
    used = set()
    for c in range(20):
        used.update(locations.pass_locations(c, 96, 22))
    assert len(used) > 90


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError):
        locations.pass_locations(0, 96, 0)
    with pytest.raises(ValueError):
        locations.pass_locations(-1, 96, 22)


def test_rotation_maps_cells_through_the_centre():
    assert locations.rotated_180(0, 8, 12) == 95
    assert locations.rotated_180(locations.rotated_180(17, 8, 12), 8, 12) == 17
