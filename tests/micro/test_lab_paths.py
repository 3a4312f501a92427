"""Drained biaxial compression of a dense and a loose 400-disk packing (issue 14's measures).

Frictional disks (k_n = 1e5, k_t = k_n/2, μ = 0.5), σ11 = −100 held, F22 = 1 − ε_a to
ε_a = 0.15 in 75 increments.  The dense packing is compressed frictionlessly (φ ≈ 0.84), the
loose one with the run's friction (φ ≈ 0.79).  What soil mechanics expects, tested
qualitatively: the dense sample peaks early and dilates, then softens towards a critical
state; the loose one contracts, without a peak above its critical state; both end at the same
critical state (the same q/p and packing fraction within the fluctuations of a 400-disk cell).
The stress-controlled σ11 meets its target within 1e-3 at every increment.
"""

import numpy as np
import pytest

from micro_worker.dem.mixed import MixedParams, biaxial_compression, run_mixed
from micro_worker.dem.packing import generate_packing
from micro_worker.dem.relax import LinearCoulomb, RelaxParams
from services.studies import characteristic_states

PRESSURE = 100.0
STRAIN, STEPS = 0.15, 75
SEED = 0  # bench/bench_mixed.py measures seed 5


def _run(friction):
    state, report = generate_packing(
        400, 0.5, 0.7, pressure=PRESSURE, seed=SEED, kn=1e5, friction=friction
    )
    params = RelaxParams(contact=LinearCoulomb(kn=1e5, kt=5e4, mu=0.5))
    res = run_mixed(state, biaxial_compression(PRESSURE, STRAIN, STEPS), params, MixedParams())
    assert res.status == "done", res.message
    ea = np.array([1.0 - F[1][1] for F in res.F])
    chars = characteristic_states(ea, res.q_over_p, res.volumetric_strain, res.p)
    phi_end = report.packing_fraction / (1.0 + res.volumetric_strain[-1])
    return res, ea, chars, report.packing_fraction, phi_end


@pytest.fixture(scope="module")
def dense():
    return _run(0.0)


@pytest.fixture(scope="module")
def loose():
    return _run(0.5)


@pytest.mark.parametrize("which", ["dense", "loose"])
def test_the_confining_stress_is_held_at_every_increment(which, request):
    res = request.getfixturevalue(which)[0]
    mp = MixedParams()
    assert max(res.stress_error) <= mp.rtol
    sig11 = np.array(res.sigma)[1:, 0, 0]
    assert np.all(np.abs(sig11 + PRESSURE) <= mp.rtol * PRESSURE * (1 + 1e-9))


def test_dense_packing_peaks_early_and_dilates(dense):
    res, ea, chars, phi0, _ = dense
    peak, cs = chars["peak"], chars["critical_state"]
    assert phi0 > 0.83
    assert peak["abscissa"] <= 0.05  # an early peak ...
    assert cs["peak_margin"] >= 0.3  # ... well above the critical state
    assert peak["dilatancy"] > 0  # dilating at the peak
    assert res.volumetric_strain[-1] > 0.02  # and overall


def test_loose_packing_contracts_without_a_peak(loose):
    res, ea, chars, phi0, _ = loose
    cs = chars["critical_state"]
    assert phi0 < 0.81
    ev = np.array(res.volumetric_strain)
    assert ev[-1] < 0 and ev.min() < -0.005  # contraction
    # no peak before the critical state: q/p over the first 5 % of strain stays below it
    early = np.array(res.q_over_p)[(ea > 0) & (ea <= 0.05)]
    assert early.max() < cs["q_over_p"]


def test_dense_and_loose_reach_one_critical_state(dense, loose):
    # qualitative: a 400-disk cell fluctuates by 0.03–0.04 in q/p over the last 5 %
    # (docs/micro-model.md, "The laboratory paths measured"), the critical q/p is ~0.25–0.3
    cd, cl = dense[2]["critical_state"], loose[2]["critical_state"]
    assert abs(cd["q_over_p"] - cl["q_over_p"]) <= 0.1
    assert dense[4] == pytest.approx(loose[4], rel=0.01)  # the critical packing fraction
    # and it lies between the two initial states
    assert loose[3] < dense[4] < dense[3]
