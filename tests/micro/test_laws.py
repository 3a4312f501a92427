"""The contact-law registry: records, round trips, errors, variants; the kernel's pinned bits."""

import dataclasses
import json
import math

import numpy as np
import pytest

from micro_worker.dem.contact.kernel import (
    Bodies,
    History,
    Pairs,
    Sums,
    contact_forces_shaped,
    law_force,
    law_stiffness,
    pair_forces,
)
from micro_worker.dem.contact.laws import (
    DEFAULT_LAW,
    LAW_LINEAR_COULOMB,
    LAWS,
    LAWS_BY_CODE,
    ContactLaw,
    LinearCoulomb,
    law_class,
    law_from_array,
    law_from_dict,
)
from micro_worker.dem.relax import LinearCoulomb as RelaxLinearCoulomb
from micro_worker.dem.relax import RelaxParams
from micro_worker.service.store import params_from_dict, params_to_dict

SAMPLES = [LinearCoulomb(), LinearCoulomb(kn=2.0e4, kt=0.0, mu=0.0), LinearCoulomb(mu=math.inf)]


def test_registry():
    assert LAWS == {"linear_coulomb": LinearCoulomb}
    assert LAWS_BY_CODE == {LAW_LINEAR_COULOMB: LinearCoulomb}
    assert DEFAULT_LAW is LinearCoulomb and law_class("linear_coulomb") is LinearCoulomb
    assert RelaxLinearCoulomb is LinearCoulomb
    law = LinearCoulomb()
    assert (law.kn, law.kt, law.mu, law.code) == (1.0e5, 5.0e4, 0.5, 0)
    assert LinearCoulomb.param_names() == ("kn", "kt", "mu")
    assert isinstance(law, ContactLaw)
    assert dataclasses.asdict(law) == {"kn": 1.0e5, "kt": 5.0e4, "mu": 0.5, "code": 0}


@pytest.mark.parametrize("law", SAMPLES)
def test_round_trips(law):
    assert law_from_dict(json.loads(json.dumps(law.to_dict()))) == law
    assert law_from_array(law.code, law.array()) == law
    assert law.array().dtype == np.float64
    np.testing.assert_array_equal(law.array(), [law.kn, law.kt, law.mu])


def test_dict_of_the_default_law_is_that_of_store_format_1():
    """No name, no code: the JSON of the set-up files written so far is unchanged."""
    law = LinearCoulomb(kn=1.0e5, kt=2.5e4, mu=0.3)
    assert list(law.to_dict()) == ["kn", "kt", "mu"]
    for params in (RelaxParams(), RelaxParams(contact=law, max_iter=17)):
        old = dataclasses.asdict(params)
        old["contact"].pop("code")
        # fields added since (left out at their defaults, so earlier files stay identical)
        for added in ("spring_update", "stall_window", "preconditioner", "precon_shift"):
            old.pop(added)
        new = params_to_dict(params)
        assert json.dumps(new) == json.dumps(old)
        assert json.dumps(new, sort_keys=True) == json.dumps(old, sort_keys=True)
        # read back, a file of format 1 relaxes as before (the penalty mass) and writes itself
        # out unchanged; "auto" in the periodic cell is that mass too
        read = params_from_dict(json.loads(json.dumps(old)))
        assert read == params == params.with_(preconditioner="auto")
        assert read.effective_preconditioner() == "penalty"
        assert params_to_dict(read) == new
    # an integer stays an integer (json.dumps of the dict is unchanged)
    assert json.dumps(law_from_dict({"kn": 100000, "kt": 50000, "mu": 0}).to_dict()) == (
        '{"kn": 100000, "kt": 50000, "mu": 0}'
    )
    assert law_from_dict({}) == LinearCoulomb()
    assert law_from_dict({"law": "linear_coulomb", "mu": 0.1}) == LinearCoulomb(mu=0.1)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(kn=0.0), ["linear_coulomb.kn", "(0.0, inf]"]),
        (dict(kn=-1.0), ["linear_coulomb.kn", "(0.0, inf]"]),
        (dict(kt=-1.0), ["linear_coulomb.kt", "[0.0, inf]"]),
        (dict(mu=-0.1), ["linear_coulomb.mu", "[0.0, inf]"]),
        (dict(mu=math.nan), ["linear_coulomb.mu", "[0.0, inf]"]),
        (dict(kn="1e5"), ["linear_coulomb.kn", "not a real number"]),
        (dict(kt=True), ["linear_coulomb.kt", "not a real number"]),
    ],
)
def test_bad_parameters_are_named(kwargs, words):
    for build in (lambda: LinearCoulomb(**kwargs), lambda: law_from_dict(kwargs)):
        with pytest.raises(ValueError) as info:
            build()
        for word in words:
            assert word in str(info.value)


def test_bad_dicts_and_arrays():
    with pytest.raises(ValueError, match=r"'hertz' is not one of \['linear_coulomb'\]"):
        law_from_dict({"law": "hertz", "kn": 1.0})
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['code', 'k_n'\]"):
        law_from_dict({"k_n": 1.0, "code": 0})
    with pytest.raises(ValueError, match="expected a dict"):
        law_from_dict([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="code 7 is not one of"):
        law_from_array(7, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="2 parameters given"):
        law_from_array(0, [1.0, 2.0])


def test_defaults_of_jobs_and_command_line():
    assert LinearCoulomb.from_spec(kn=3.0e4) == LinearCoulomb(kn=3.0e4, kt=1.5e4, mu=0.5)
    assert LinearCoulomb.from_spec(kn=3.0e4, kt=0.0, mu=0.2) == LinearCoulomb(3.0e4, 0.0, 0.2)
    assert LinearCoulomb.from_spec() == LinearCoulomb()


def test_contact_time_and_stiffness():
    for law in (LinearCoulomb(), LinearCoulomb(kn=1.0e4, kt=2.0e4), LinearCoulomb(kt=0.0)):
        k_eff = max(law.kn, 2.0 * law.kt)
        assert law.contact_time() == math.pi * math.sqrt(0.5 / k_eff)
        assert law.stiffness() == (law.kn, law.kt)
        assert law_stiffness(law.code, law.array()) == law.stiffness()


def test_variants():
    law = LinearCoulomb(kn=2.0e5, kt=1.0e5, mu=0.3)
    assert law.sticking() == LinearCoulomb(kn=2.0e5, kt=1.0e5, mu=math.inf)
    assert law.normal_force_probe() == LinearCoulomb(kn=2.0e5, kt=1.0e5, mu=1.0)
    assert law.slip_limit(10.0) == 3.0 and law.sticking().slip_limit(10.0) == math.inf
    delta, du_t, spring = 1e-3, -5e-3, 80.0  # trial f_t = 80 + 500 = 580 > μ f_n = 60
    assert law_force(law.code, law.array(), delta, du_t, spring) == (200.0, 60.0)
    assert law_force(law.code, law.sticking().array(), delta, du_t, spring) == (200.0, 580.0)
    # the probe: a huge committed spring is capped to f_n
    assert law_force(law.code, law.normal_force_probe().array(), delta, 0.0, 1e300) == (
        200.0,
        200.0,
    )
    assert law_force(99, law.array(), delta, du_t, spring) == (0.0, 0.0)


def _pinned_case(call):
    """Four disks, 5 pairs (one across an image), loaded springs, two calls of the kernel."""
    x = np.array([[0.0, 0.0], [0.95, 0.1], [0.3, 0.9], [1.7, 0.2]])
    r = np.array([0.5, 0.5, 0.55, 0.45])
    pi = np.array([0, 0, 1, 1, 2])
    pj = np.array([1, 2, 2, 3, 3])
    shift = np.zeros((5, 2))
    shift[4] = [1.7 - 0.3 - 1.7 + 0.3 - 1.0 + 1.95 - 1.7 + 0.3, 0.2 - 0.9 + 0.9 - 0.2 - 0.01]
    spring = np.array([3.0, -2.0, 0.0, 1.0, 0.0])
    normal = np.array([[0.99, 0.1], [0.3, 0.95], [0.0, 1.0], [1.0, 0.0], [1.0, 0.0]])
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    offset = np.zeros(5)
    touching = np.array([True, True, False, True, False])
    weight = np.array([1.0, 0.5, 1.0, 1.0, 1.0])
    theta0 = np.array([0.0, 0.001, -0.002, 0.0005])
    law = np.array([1.0e5, 5.0e4, 0.3])
    out = []
    for _ in range(2):
        x = x + 1e-3 * np.array([[0.1, -0.2], [-0.3, 0.1], [0.2, 0.2], [-0.1, 0.05]])
        theta = theta0 + 1e-3 * np.array([0.5, -0.2, 0.3, 0.1])
        force, torque, stress = np.zeros((4, 2)), np.zeros(4), np.zeros((2, 2))
        res = call(
            x, theta, theta0, r, r, pi, pj, shift, spring, normal, offset, touching, 0, law,
            force, torque, stress, weight,
        )  # fmt: skip
        theta0 = theta
        out += [float(v) for v in res] + list(force.ravel()) + list(torque) + list(stress.ravel())
        out += list(spring) + list(normal.ravel()) + [float(t) for t in touching]
    return out


# the outputs of the kernel before its refactoring into geometry → law → accumulate
# (commit ab791e8), as hexadecimal floats: the refactored kernel reproduces every bit
PINNED = """
0x1.0000000000000p+2 0x1.ebde859d167b9p+14 0x1.b7924c9efc6d4p-2 0x0.0p+0 -0x1.66b79181be7e1p+12
-0x1.4373095f4c1a3p+12 -0x1.b7c2b3970fffap+13 0x1.2630bf0d7cba6p+10 0x1.cedf3492d1400p+0
0x1.910d3e3fde807p+12 0x1.358802af25541p+14 -0x1.2e4cc947e329bp+11 -0x1.2603bc3eb88efp+6
0x1.0903892b8fb3fp+11 -0x1.83479fe0a53f0p+7 0x1.baf3ecda3dde0p+10 -0x1.3d59f907ba996p+14
-0x1.3fa4049a2d12ep+11 0x1.0ae9c63d02ef6p+10 -0x1.52374d2ab6561p+12 -0x1.9f8a89e312b06p+7
0x1.802b2360ad1edp+9 0x1.99c5bd7aae1cep+1 -0x1.39568bd796929p+12 0x0.0p+0 0x1.fd2aebeb37b2cp-1
0x1.ae3d8064a04a9p-4 0x1.43c8ece1a7921p-2 0x1.e5bb32bce508bp-1 -0x1.42b07f787c659p-1
0x1.8d82fc55297fep-1 0x1.fb83f6505bc5bp-1 0x1.0e77ab659641bp-3 0x1.0000000000000p+0 0x0.0p+0
0x1.0000000000000p+0 0x1.0000000000000p+0 0x1.0000000000000p+0 0x1.0000000000000p+0 0x0.0p+0
0x1.0000000000000p+2 0x1.ec376b04cd4c6p+14 0x1.b722a7e00430fp-2 0x0.0p+0 -0x1.682083d7ad71ap+12
-0x1.4221b2efd9461p+12 -0x1.b4e9ded2b2287p+13 0x1.252b5014dffe9p+10 -0x1.7a5b19a492da0p+5
0x1.902d4127fc7f0p+12 0x1.353a3dec16ba1p+14 -0x1.2eacc47ab6712p+11 -0x1.2318c8c35d525p+6
0x1.08006e85548aap+11 -0x1.a7d7cfbdfd4d0p+7 0x1.baf0074d8c324p+10 -0x1.3dfb6816ccccfp+14
-0x1.3adc8e69746c9p+11 0x1.0e0b410156efap+10 -0x1.518260ba64a44p+12 -0x1.b3424fff34512p+7
0x1.88bf92fb4690fp+9 0x1.cf68eae0d3548p+4 -0x1.393e0c12ff356p+12 0x0.0p+0 0x1.fd26010a6eadfp-1
0x1.afb1525502407p-4 0x1.43c0a56effd89p-2 0x1.e5bc93eb9c2a8p-1 -0x1.4283ec4575290p-1
0x1.8da7277f5f62bp-1 0x1.fb85b2e09bd87p-1 0x1.0e438324e9a48p-3 0x1.0000000000000p+0 0x0.0p+0
0x1.0000000000000p+0 0x1.0000000000000p+0 0x1.0000000000000p+0 0x1.0000000000000p+0 0x0.0p+0
"""


def _tuples(x, th, th0, a, b, pi, pj, sh, sp, nm, of, tc, law, params, f, t, s, w):
    return pair_forces(
        Bodies(x, th, th0, a, b), Pairs(pi, pj, sh, w), History(sp, nm, of, tc), law, params,
        Sums(f, t, s),
    )  # fmt: skip


@pytest.mark.parametrize("call", [contact_forces_shaped, _tuples])
def test_kernel_bits_are_pinned(call):
    assert [v.hex() for v in _pinned_case(call)] == PINNED.split()
