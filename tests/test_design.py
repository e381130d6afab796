"""The regulator design: P from SciPy, and every invalid design rejected by name."""

import numpy as np
import pytest

from controller.design import DesignError, STRDesign

SEED_P = np.array([[1.18125, 0.125], [0.125, 0.1953125]])
G = np.diag([10.0, 10.0, 5.0])


def test_P_matches_seed_and_residual_is_tiny():
    d = STRDesign(2.0, 0.8, np.eye(2), G, 1)
    np.testing.assert_allclose(d.P, SEED_P, rtol=0, atol=1e-12, err_msg="P differs from the seed's")
    assert d.lyapunov_residual() < 1e-12, d.lyapunov_residual()
    np.testing.assert_allclose(d.PB, SEED_P[:, 1], rtol=0, atol=1e-12, err_msg="PB")
    assert np.all(np.linalg.eigvalsh(d.P) > 0)


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        (dict(wn=2.0, zeta=-0.1), "not Hurwitz"),
        (dict(wn=0.0, zeta=0.8), "not Hurwitz"),
        (dict(Q=np.array([[1.0, 0.0], [0.0, -1.0]])), "Q must be positive definite"),
        (dict(Q=np.array([[1.0, 0.5], [0.0, 1.0]])), "Q must be symmetric"),
        (dict(Gamma=-G), "Gamma must be positive definite"),
        (dict(Gamma=np.eye(2)), "Gamma must be 3x3"),
        (dict(sgn_b=0), "sgn(b)"),
    ],
)
def test_invalid_designs_are_rejected(kwargs, needle):
    base = dict(wn=2.0, zeta=0.8, Q=np.eye(2), Gamma=G, sgn_b=1)
    base.update(kwargs)
    with pytest.raises(DesignError, match=None) as ei:
        STRDesign(**base)
    assert needle in str(ei.value), str(ei.value)
