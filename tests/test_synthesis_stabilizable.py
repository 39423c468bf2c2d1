"""Models no gain can stabilize are split off as failed, not left to empty the gain range."""

import numpy as np
import pytest

from symslide.synthesis.robust import LinearModels, SynthesisError, stabilizable, stable_gain


def models(radii: list[float]) -> LinearModels:
    """Scalar models x+ = rho x (gain-independent), one per radius."""
    S = len(radii)
    A = np.asarray(radii, float).reshape(S, 1, 1)
    def z(*shape: int) -> np.ndarray:
        return np.zeros((S, *shape))

    return LinearModels(A=A, A_k=z(1, 1), B_d=z(1, 6), B_v=z(1, 2), B_v_k=z(1, 2), b_k=z(1), C_f=z(2, 1),
                        C_tau=z(3, 1), C_tau_k=z(3, 1), f0=z(2), tau0=z(3), w=z(6), slide=z(6), sigma=z(2),
                        k0=0.02, index=np.arange(10, 10 + S), failed=np.array([3]))


def test_never_stable_models_become_failed_and_the_rest_keep_a_gain_range():
    L = models([0.5, 1.2, 0.9, 1.0])
    assert stable_gain(L) == 0.0  # the range the tuner would optimize over is empty
    kept, lost = stabilizable(L)
    assert lost.tolist() == [11, 13]
    assert kept.index.tolist() == [10, 12] and sorted(kept.failed.tolist()) == [3, 11, 13]
    assert stable_gain(kept) > 0.0


def test_all_stable_is_unchanged_and_none_stable_is_an_error():
    L = models([0.1, 0.2])
    kept, lost = stabilizable(L)
    assert kept is L and lost.size == 0
    with pytest.raises(SynthesisError, match="no sampled model is stable"):
        stabilizable(models([1.5, 2.0]))
