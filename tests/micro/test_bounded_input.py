"""Input that would make an RVE evaluation allocate by the size of a wild F: bounded, named.

Reproduced on main 89e4b14 (issue 13, item 6): a solve request with F = 2000·I took 2.58 GB in
one worker (the search grid of the stretched cell: one bin per cut-off length of its area), and
F = 3000·I a MemoryError after which 2.9 GB stayed resident and the next request failed too.
"""

import uuid

import numpy as np
import pytest

from macro_server.fe.material import (
    STATUS_NONPOSITIVE_JACOBIAN,
    STATUS_STRETCH_LIMIT,
    unevaluable_status,
)
from micro_worker.dem.neighbors import build_pairs
from micro_worker.dem.relax import RelaxParams, relax
from micro_worker.limits import MAX_STRETCH, overstretched
from micro_worker.service import wire

from helpers import shear


def _brute_pairs(x, radii, h, skin):
    """Every pair within r_i + r_j + skin through the minimum image, by all pairs."""
    hinv = np.linalg.inv(h)
    found = set()
    for i in range(len(x)):
        for j in range(i + 1, len(x)):
            s = hinv @ (x[j] - x[i])
            d = h @ (s - np.round(s))
            if d @ d < (radii[i] + radii[j] + skin) ** 2:
                found.add((i, j))
    return found


@pytest.mark.parametrize("stretch", [1.0, 40.0, 1e6, 1e12])
def test_a_stretched_cell_gives_every_pair_with_a_bounded_grid(stretch):
    """A 6 × 6 cluster of touching disks in a cell stretched ``stretch``-fold: the pair list
    is exactly the brute-force one, however many cut-off lengths the cell spans (the grid's
    bins are capped at ~4 n; uncapped, 1e6 asks numpy for a table of 5e13 bins and 1e12
    overflows int64)."""
    r = 0.5
    g = np.arange(6) * 2 * r * 0.999
    x = np.array([[a + 1.0, b + 1.0] for a in g for b in g])
    radii = np.full(len(x), r)
    h = np.diag([8.0, 8.0]) * stretch
    pairs = build_pairs(x, radii, h, 0.1)
    assert pairs.ok
    got = set(zip(pairs.i.tolist(), pairs.j.tolist()))
    assert got == _brute_pairs(x, radii, h, 0.1)
    assert len(got) >= 2 * 6 * 5  # the lattice's neighbours at least


def test_the_admissible_stretch_is_named_at_every_entry():
    """F beyond [1/MAX_STRETCH, MAX_STRETCH]: relax and the wire refuse it naming F and the
    range; the macro problem of an RVE material flags the point (STRETCH_LIMIT) without calling
    the material."""
    from micro_worker.dem.packing import generate_packing

    assert MAX_STRETCH == 100.0
    F_ok = np.diag([MAX_STRETCH * 0.99, 1.0 / (MAX_STRETCH * 0.99)])
    F_far = np.array([[1.0, 150.0], [0.0, 1.0]])  # simple shear γ = 150: stretch ≈ 150
    F_crushed = np.diag([1.0, 0.5 / MAX_STRETCH])
    huge = np.diag([1e200, 1e200])  # det overflows to inf
    mask = overstretched(np.stack([np.eye(2), F_ok, F_far, F_crushed, huge]))
    assert mask.tolist() == [False, False, True, True, True]
    state = generate_packing(16, seed=4)[0]
    with pytest.raises(ValueError, match=r"F_new: a principal stretch .*\[1/100, 100\]"):
        relax(state, F_far, RelaxParams())
    fields = dict(
        job="jobs/a", request=uuid.uuid4().hex, step=0, points=np.array([3, 9], np.int64),
        F=np.stack([shear(0.01), F_far]), tangent=False, persist=False,
    )  # fmt: skip
    with pytest.raises(wire.WireError) as info:
        wire.decode(wire.encode("solve", **fields))
    assert (
        info.value.field == "F"
        and "[1/100, 100]" in str(info.value)
        and "point 9" in str(info.value)
    )
    Fs = np.stack([shear(0.01), F_far, np.zeros((2, 2))])
    status = unevaluable_status(Fs, rve=True)
    assert status.tolist() == [0, STATUS_STRETCH_LIMIT, STATUS_NONPOSITIVE_JACOBIAN]
    # a continuum law is evaluated at any stretch (only det F <= 0 is refused)
    assert unevaluable_status(Fs).tolist() == [0, 0, STATUS_NONPOSITIVE_JACOBIAN]


def test_the_wire_version_is_an_integer():
    """``v = 2.0`` and ``v = True`` were accepted (2.0 == 2 in Python)."""
    import msgpack

    fields = dict(
        job="jobs/a", request=uuid.uuid4().hex, step=0, points=np.array([0], np.int64),
        F=np.eye(2)[None], tangent=False, persist=False,
    )  # fmt: skip
    good = msgpack.unpackb(wire.encode("solve", **fields), raw=False)
    for version in (2.0, True, "2"):
        bad = msgpack.packb({**good, "v": version})
        with pytest.raises(wire.WireError) as info:
            wire.decode(bad)
        assert info.value.field == "v"
    assert wire.decode(msgpack.packb(good))["v"] == 2
