"""The compiled exponential of the real-time plant against SciPy's ``expm``."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from controller.zoh import expm_small, zoh, zoh_advance

SEED_A = np.array([[0.0, 1.0], [-1.6, -1.1]])
SEED_B = np.array([0.0, 1.4])


@pytest.mark.parametrize("dt", [0.0, 1e-9, 1e-6, 3.7e-4, 1e-3, 2.5e-3, 0.1, 1.0, 10.0, 1000.0])
def test_zoh_advance_is_the_exact_hold_step(dt):
    """Every interval the real-time plant steps over (an actuation arriving anywhere in a period,
    a long gap), to a few ulps of the state's size: the same exactness as the lockstep plant."""
    x = np.array([0.4, -0.2])
    Ad, Bd = zoh(SEED_A, SEED_B, dt)
    ref = Ad @ x + Bd * 0.3
    got = zoh_advance(SEED_A, SEED_B, x, 0.3, dt)
    assert np.max(np.abs(got - ref)) <= 8 * np.finfo(float).eps * max(np.max(np.abs(ref)), 1.0), (got, ref)


def test_expm_small_matches_scipy_on_any_small_matrix():
    """Random 2x2..4x4 matrices of 1-norm up to ~20 (squaring included): relative error below
    1e-11; below 1e-15 where no squaring is needed (norm <= 1/2, every per-period step)."""
    rng = np.random.default_rng(7)
    for _ in range(500):
        n = int(rng.integers(2, 5))
        M = rng.normal(size=(n, n)) * rng.uniform(0.0, 5.0)
        ref = expm(M)
        assert np.max(np.abs(expm_small(M) - ref)) <= 1e-11 * np.max(np.abs(ref))
        small = M * (0.5 / max(np.abs(M).sum(axis=0).max(), 1e-300))
        ref = expm(small)
        assert np.max(np.abs(expm_small(small) - ref)) <= 4 * np.finfo(float).eps * np.max(np.abs(ref))
