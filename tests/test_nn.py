"""The functional-link network and its weight law (98)."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py.controllers import nn

SCALE = (1.0, 1.0, 0.1, 0.05, 5.0, 4.0, 1.5)


def basis(seed=0, n=20):
    return nn.FunctionalLinkBasis.random(n, SCALE, seed)


def test_features_are_sigmoids_in_unit_interval_and_seeded():
    b = basis()
    x = np.array([0.1, -0.2, 0.05, 0.014, 4.7, 4.08, 1.38])
    phi = b.features(x)
    assert phi.shape == (20,)
    assert np.all((phi > 0) & (phi < 1))
    z = b.v @ (x / np.array(SCALE)) + b.b
    np.testing.assert_allclose(phi, 1 / (1 + np.exp(-z)), rtol=1e-12)
    np.testing.assert_array_equal(basis(0).v, b.v)
    assert not np.array_equal(basis(1).v, b.v)


def test_basis_is_read_only_and_validated():
    b = basis()
    with pytest.raises(ValueError):
        b.v[0, 0] = 1.0
    with pytest.raises(ValueError, match="positive"):
        nn.FunctionalLinkBasis.random(20, (1.0, 0.0, 1, 1, 1, 1, 1), 0)
    with pytest.raises(ValueError, match="neuron"):
        nn.FunctionalLinkBasis.random(0, SCALE, 0)


def test_update_is_pure():
    rng = np.random.default_rng(3)
    w = rng.standard_normal((20, 2))
    w_copy = w.copy()
    nn.update(w, rng.random(20), np.array([0.1, -0.2]), 30.0, 0.5, 0.02)
    np.testing.assert_array_equal(w, w_copy)


def test_normalised_step_tends_to_the_continuous_law():
    rng = np.random.default_rng(4)
    w, phi, e = rng.standard_normal((20, 2)), rng.random(20), np.array([0.3, -0.1])
    for dt in (1e-3, 1e-5):
        a = nn.update(w, phi, e, 30.0, 0.5, dt, "normalised") - w
        b = nn.update(w, phi, e, 30.0, 0.5, dt, "euler") - w
        assert np.linalg.norm(a - b) / np.linalg.norm(b) < 30.0 * dt * (phi @ phi + 1.0) * 1.01


def test_both_discretisations_share_the_fixed_point_of_98():
    rng = np.random.default_rng(5)
    phi, e = rng.random(20), np.array([0.2, 0.05])
    w_star = np.outer(phi, e) / (0.5 * np.linalg.norm(e))     # phi e^T = k |e| W
    for disc in ("normalised", "euler"):
        np.testing.assert_allclose(nn.update(w_star, phi, e, 30.0, 0.5, 0.02, disc), w_star, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.001, 0.1))
def test_weights_stay_bounded_under_bounded_errors(seed, dt):
    """With the e-modification, ||W|| stays below ||phi||_max / k (+ its start) for any errors."""
    rng = np.random.default_rng(seed)
    w = np.zeros((20, 2))
    bound = np.sqrt(20) / 0.5
    for _ in range(300):
        phi = rng.random(20)
        e = rng.uniform(-5, 5, 2)
        w = nn.update(w, phi, e, 30.0, 0.5, dt)
        assert np.linalg.norm(w) <= bound * 1.0001


def test_unknown_discretisation_is_refused():
    with pytest.raises(ValueError, match="discretisation"):
        nn.update(np.zeros((2, 2)), np.ones(2), np.ones(2), 1.0, 1.0, 0.1, "rk4")
