"""The value lattice: keys of lattice points, first value kept, bytes round trip, refusals."""
from __future__ import annotations

import numpy as np
import pytest

from surfr.errors import InputError
from surfr.model import lattice as lattice_module
from surfr.model.lattice import KEY_RESOLUTION, ValueLattice, key_resolution, pack_keys


@pytest.mark.parametrize("resolution, family", [(128, 4096), (512, 4096), (96, 3072),
                                                (100, 3200), (511, 4088), (33, 2112)])
def test_every_resolution_has_integer_coordinates_in_its_familys_unit(resolution, family):
    assert key_resolution(resolution) == family
    assert family % resolution == 0 and family <= KEY_RESOLUTION < 2 * family


def test_keys_are_distinct_per_point_and_refuse_out_of_range():
    coordinates = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 0], [1, 0, 0], [-3000, 2999, -1]])
    assert len(set(pack_keys(coordinates).tolist())) == 5
    with pytest.raises(ValueError):
        pack_keys(np.array([[40000, 0, 0]]))


def test_first_value_of_a_key_is_kept_and_tables_are_apart():
    lattice = ValueLattice()
    lattice.add("m/fp32", 4096, np.array([3, 1]), np.array([0.3, 0.1]))
    lattice.add("m/fp32", 4096, np.array([1, 2]), np.array([9.0, 0.2]))
    found, values = lattice.lookup("m/fp32", 4096, np.array([1, 2, 3, 4]))
    assert found.tolist() == [True, True, True, False]
    np.testing.assert_allclose(values[:3], [0.1, 0.2, 0.3])
    assert not lattice.lookup("m/int8", 4096, np.array([1]))[0].any()
    assert not lattice.lookup("m/fp32", 3072, np.array([1]))[0].any()
    assert len(lattice) == 3 and lattice.nbytes == 3 * 12


def test_bytes_round_trip_and_corrupt_bytes_are_refused():
    lattice = ValueLattice()
    lattice.add("m/fp32", 4096, np.array([7, 5]), np.array([-1.0, 2.0]))
    lattice.add("m/int8", 3072, np.array([1]), np.array([0.5]))
    again = ValueLattice.from_bytes(lattice.to_bytes())
    assert again.lookup("m/fp32", 4096, np.array([5, 7]))[1].tolist() == [2.0, -1.0]
    assert again.lookup("m/int8", 3072, np.array([1]))[1].tolist() == [0.5]
    for corrupt in (b"", b"not a lattice", lattice.to_bytes()[:-20]):
        with pytest.raises(InputError):
            ValueLattice.from_bytes(corrupt)


def test_built_levels_are_kept_up_to_a_byte_budget_least_recently_used_first_out(monkeypatch):
    """A client sliding through resolutions builds levels for each family; the lattice keeps
    ``MAX_LEVEL_BYTES`` of them, dropping the level used least recently."""
    monkeypatch.setattr(lattice_module, "MAX_LEVEL_BYTES", 3000)
    values = ValueLattice()
    for name in ("a", "b", "c"):
        values.remember_level((name,), name.upper(), 1000)
    assert values.nbytes == 3000
    assert values.recall_level(("a",)) == "A"          # now the most recent
    values.remember_level(("d",), "D", 1000)            # over budget: b goes
    assert values.recall_level(("b",)) is None
    assert [values.recall_level((n,)) for n in "acd"] == ["A", "C", "D"]
    assert values.nbytes == 3000
    values.remember_level(("huge",), "H", 5000)         # one level alone is still kept
    assert values.recall_level(("huge",)) == "H" and values.nbytes == 5000
