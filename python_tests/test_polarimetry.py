"""The rig's least-squares reconstruction (Rust core via ctypes) against
Azzam's Fourier method: the paper's Fig. 14 experiment."""

import warnings

import numpy as np
import pytest

from pbrdf_mitsuba import polarimetry as pm


def random_valid_mueller(n, rng):
    """Physically valid Mueller matrices: convex mixtures of Mueller-Jones
    matrices of random Jones matrices, normalized to M00 = 1."""
    def mueller_jones(j):
        # M = A (J ⊗ J*) A⁻¹ with the Stokes–coherency map A.
        a = np.array([[1, 0, 0, 1], [1, 0, 0, -1], [0, 1, 1, 0], [0, 1j, -1j, 0]])
        k = np.einsum("nij,nkl->nikjl", j, j.conj()).reshape(-1, 4, 4)
        return np.real(a @ k @ np.linalg.inv(a))
    m = 0
    w = rng.dirichlet(np.ones(3), size=n)
    for c in range(3):
        j = rng.normal(size=(n, 2, 2)) + 1j * rng.normal(size=(n, 2, 2))
        m = m + w[:, c, None, None] * mueller_jones(j)
    return m / m[:, :1, :1]


def intensities(m, thetas):
    rows = np.array([np.outer(a, p).ravel() for p, a in pm.settings(thetas)])  # K × 16
    return m.reshape(len(m), 16) @ rows.T


def test_design_conditioning_matches_the_spec():
    d = pm.Design(pm.uniform_angles(36))
    assert d.rank == 16 and abs(d.condition - 13.0) < 0.1
    for k, rank in [(16, 14), (20, 12), (21, 14)]:
        with pytest.warns(UserWarning, match=f"rank-deficient \\(rank {rank} of 16\\)"):
            assert pm.Design(pm.uniform_angles(k)).rank == rank
        assert pm.Design(pm.uniform_angles(k, jitter_deg=1.0, seed=k), warn=False).rank == 16


def test_the_rigs_design_has_full_rank_for_every_k_from_16():
    """Uniform settings alias below K = 25 (K = 16 has rank 14); the rig's
    retarder_angles determine all 16 entries for every K ≥ 16, as well
    conditioned as uniform ones from K = 25 on."""
    conditions = {}
    for k in range(16, 101):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # neither rank-deficient nor ill-conditioned
            d = pm.Design(pm.retarder_angles(k))
        assert d.rank == 16, (k, d.rank)
        conditions[k] = d.condition
    assert max(conditions.values()) == pytest.approx(conditions[16], abs=0.1) and conditions[16] < 70
    assert all(abs(conditions[k] - 13.0) < 0.1 for k in range(pm.UNIFORM_FROM, 101))
    np.testing.assert_array_equal(pm.retarder_angles(36), pm.uniform_angles(36))


# Truncated SVD threshold for the Fig. 14 comparison: with σ = 1° jitter a
# design that is rank-deficient when uniform (K = 16, 20, 21, and most K < 25)
# becomes full-rank but ill-conditioned (condition 90–330 at K = 16), and
# plain least squares then amplifies the 1 % noise past Azzam's error.
RCOND = 1e-2


def test_fig14_least_squares_with_jitter_beats_azzam():
    rng = np.random.default_rng(14)
    m = random_valid_mueller(10_000, rng)
    rows = []
    for k in range(12, 41):
        uni, jit = pm.uniform_angles(k), pm.uniform_angles(k, jitter_deg=1.0, seed=k)
        f_uni = intensities(m, uni) + rng.normal(scale=0.01, size=(len(m), k))
        f_jit = intensities(m, jit) + rng.normal(scale=0.01, size=(len(m), k))
        err = lambda est: float(np.sqrt(np.mean((est - m) ** 2)))
        ls_jit = err(pm.Design(jit, warn=False, rcond=RCOND).solve(f_jit))
        az_uni = err(pm.azzam(uni, f_uni))
        az_jit = err(pm.azzam(jit, f_jit))
        rows.append((k, ls_jit, az_uni, az_jit))
        if k < 16:
            # 16 unknowns from fewer intensities: M is not determined, and the
            # design says so.
            assert pm.Design(jit, warn=False).rank == k
        # Azzam's sums assume uniform angles: on jittered ones LS wins at every
        # K. On uniform ones they alias below K = 25 (LS wins); from K = 25 on
        # they are exact and Azzam *is* the least-squares estimator on the
        # optimal (uniform) design, which the jittered one trails by ≤ 15 %.
        assert ls_jit < az_jit, (k, ls_jit, az_jit)
        if k < 25:
            assert ls_jit < az_uni, (k, ls_jit, az_uni)
        else:
            assert ls_jit < 1.15 * az_uni, (k, ls_jit, az_uni)
    # With enough uniform samples (K ≥ 25) Azzam's sums are exact and the two
    # methods agree; below that they alias, and Azzam fails badly.
    by_k = {r[0]: r for r in rows}
    assert by_k[36][2] < 1.1 * by_k[36][1] and by_k[12][2] > 5 * by_k[12][1]
    print("K, RMSE LS(jittered), Azzam(uniform), Azzam(jittered)")
    for r in rows:
        print("%d %.4f %.4f %.4f" % r)
