"""services.studies.characteristic_states and mixed_abscissa on synthetic curves: the peak, the
critical-state window and its extension, the abscissa of each mixed path."""

import numpy as np
import pytest

from services.studies import STEADY_SLOPE, characteristic_states, mixed_abscissa


def test_known_peak_and_plateau():
    """q/p rises linearly to 0.8 at x = 0.04, falls to a plateau of 0.6 from x = 0.06; ε_v
    dilates at slope 0.5 up to x = 0.06, then stays (steady)."""
    x = np.linspace(0.0, 0.2, 101)  # dx = 0.002
    r = np.where(x <= 0.04, 20 * x, np.where(x <= 0.06, 0.8 - 10 * (x - 0.04), 0.6))
    ev = np.where(x <= 0.06, 0.5 * x, 0.03) - 0.001
    p = np.full_like(x, 100.0)
    out = characteristic_states(x, r, ev, p)
    peak, crit = out["peak"], out["critical_state"]
    assert peak["index"] == 20
    assert peak["abscissa"] == pytest.approx(0.04)
    assert peak["q_over_p"] == pytest.approx(0.8)
    assert peak["volumetric_strain"] == pytest.approx(0.019)
    assert peak["dilatancy"] == pytest.approx(0.5)  # central difference, linear there
    # window: x >= 0.2 - 0.05 (w = min(0.05, 0.2 / 3)): 26 points
    assert crit["points"] == 26 and not crit["extended"]
    assert crit["window"] == pytest.approx([0.15, 0.2])
    assert crit["q_over_p"] == pytest.approx(0.6)
    assert crit["q_over_p_std"] == pytest.approx(0.0, abs=1e-12)
    assert crit["p"] == pytest.approx(100.0)
    assert crit["volumetric_strain"] == pytest.approx(0.029)
    assert crit["dilatancy_rate"] == pytest.approx(0.0, abs=1e-10)
    assert crit["steady"] is True
    assert crit["peak_margin"] == pytest.approx(0.8 / 0.6 - 1)


def test_window_mean_std_and_slope_are_exact():
    """A plateau with alternating noise ±0.01 and ε_v rising at slope 0.1 (not steady)."""
    x = np.linspace(0.0, 0.3, 31)  # window x >= 0.25: 6 points
    r = 0.5 + 0.01 * (-1.0) ** np.arange(31)
    r[3] = 0.9
    out = characteristic_states(x, r, 0.1 * x)
    crit = out["critical_state"]
    assert out["peak"]["index"] == 3
    assert crit["points"] == 6
    assert crit["q_over_p"] == pytest.approx(0.5)
    assert crit["q_over_p_std"] == pytest.approx(0.01)
    assert crit["dilatancy_rate"] == pytest.approx(0.1)
    assert 0.1 > STEADY_SLOPE and crit["steady"] is False
    assert crit["p"] is None
    assert crit["peak_margin"] == pytest.approx(0.9 / 0.5 - 1)


def test_monotone_curve_peaks_at_the_end():
    x = np.linspace(0.0, 0.1, 51)
    r = 0.6 * (1 - np.exp(-x / 0.005))
    out = characteristic_states(x, r, -0.01 * x)
    assert out["peak"]["index"] == 50 and out["peak"]["abscissa"] == pytest.approx(0.1)
    assert out["peak"]["dilatancy"] == pytest.approx(-0.01)  # one-sided at the end
    assert out["critical_state"]["peak_margin"] == pytest.approx(0.0, abs=1e-3)
    assert out["critical_state"]["peak_margin"] >= 0


def test_short_window_is_extended_to_three_points():
    """Two increments to x = 0.004: w = 0.00133 holds only the last point; the window becomes
    the last 3 (here every) points, documented by ``extended``."""
    out = characteristic_states([0.0, 0.002, 0.004], [0.0, 0.2, 0.3], [0.0, 1e-4, 3e-4])
    crit = out["critical_state"]
    assert crit["extended"] is True and crit["points"] == 3
    assert crit["window"] == [0.0, 0.004]
    assert crit["q_over_p"] == pytest.approx(0.5 / 3)
    assert crit["dilatancy_rate"] == pytest.approx(0.075)
    assert out["peak"]["dilatancy"] == pytest.approx(0.1)  # one-sided: (3e-4 - 1e-4) / 0.002


@pytest.mark.parametrize("n", [1, 2])
def test_fewer_than_three_points_in_all(n):
    x, r, ev = [0.0, 0.01][:n], [0.1, 0.2][:n], [0.0, 0.001][:n]
    out = characteristic_states(x, r, ev)
    crit = out["critical_state"]
    assert crit["points"] == n and crit["extended"] is True
    if n == 1:
        assert crit["dilatancy_rate"] is None and crit["steady"] is False
        assert out["peak"]["dilatancy"] is None
        assert crit["peak_margin"] == pytest.approx(0.0)
    else:
        assert crit["dilatancy_rate"] == pytest.approx(0.1)


def test_nan_and_empty():
    out = characteristic_states([0.0, 0.1, 0.2, 0.3], [np.nan, 0.3, 0.5, 0.4], [0, 0, 0, 0])
    assert out["peak"]["index"] == 2
    assert characteristic_states([], [], []) == {"peak": None, "critical_state": None}
    assert characteristic_states([0.0], [np.nan], [0.0]) == {"peak": None, "critical_state": None}


def test_the_abscissa_of_each_path():
    F = [np.eye(2), [[1.0, 0.0], [0.0, 0.99]], [[1.0, 0.0], [0.0, 0.98]]]
    biax = {"11": "sigma", "12": "F", "22": "F"}
    name, x = mixed_abscissa(biax, F, [100, 100, 100])
    assert name == "axial_strain" and x == pytest.approx([0.0, 0.01, 0.02])
    shear = [[[1.01, g], [0.0, 1.0]] for g in (0.0, 0.01, 0.02)]
    assert mixed_abscissa({"11": "sigma", "12": "F", "22": "sigma"}, shear, [1, 1, 1])[0] == (
        "gamma"
    )
    assert mixed_abscissa({"11": "sigma", "12": "sigma", "22": "sigma"}, F, [1, 2, 3]) == (
        "p",
        [1.0, 2.0, 3.0],
    )
    # both F12 and F22 prescribed: the one that moves farther
    both = [[[1.0, 0.03 * k], [0.0, 1 - 0.01 * k]] for k in range(3)]
    assert mixed_abscissa({"11": "sigma", "12": "F", "22": "F"}, both, [1, 1, 1])[0] == "gamma"
