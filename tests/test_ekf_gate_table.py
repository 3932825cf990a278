"""ekf/filter.py chi2_ppf: the gate's chi-square quantiles from a table at the configured
probabilities (no scipy.special import at start-up), scipy's own values, and scipy's answer at
any other probability."""
from __future__ import annotations

import pytest
from scipy.special import chdtri
from scipy.stats import chi2

from ekf import filter as ekf_filter
from gateway.contract.config import load_config


@pytest.mark.parametrize("p", sorted(ekf_filter._CHI2_PPF))
def test_the_table_holds_scipys_values_bit_for_bit(p):
    for dof in range(1, 8):
        assert ekf_filter.chi2_ppf(p, dof) == float(chdtri(dof, 1.0 - p))
        assert ekf_filter.chi2_ppf(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-12)


def test_the_vehicle_configuration_gates_from_the_table():
    assert load_config().estimator.gate_probability in ekf_filter._CHI2_PPF


@pytest.mark.parametrize("p, dof", [(0.99, 1), (0.95, 3), (0.9999, 8), (0.6, 7)])
def test_other_probabilities_and_dimensions_ask_scipy(p, dof):
    assert ekf_filter.chi2_ppf(p, dof) == float(chdtri(dof, 1.0 - p))
    assert ekf_filter.chi2_ppf(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-12)
    assert 0.0 < ekf_filter.chi2_ppf(0.9, dof) < ekf_filter.chi2_ppf(0.99, dof)
