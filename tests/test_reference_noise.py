"""The three-cornered hat (uncertainty.reference_noise): each estimate's own per-pair error from three."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from transfusionodom.uncertainty.poses import pair_errors
from transfusionodom.uncertainty.reference_noise import hat_sd, hat_variances, who_errs, with_reference
from transfusionodom.geometry import cam_from_velo, chain, euler_to_matrix
from transfusionodom.io.formats import write_poses


def _poses(c: np.ndarray) -> np.ndarray:
    """(N, 6) components [x y z roll pitch yaw] -> (N, 4, 4) relative poses."""
    T = np.tile(np.eye(4), (len(c), 1, 1))
    T[:, :3, :3] = euler_to_matrix(torch.as_tensor(c[:, 3:])).numpy()
    T[:, :3, 3] = c[:, :3]
    return T


def _three(rng, n, sds, shared=None):
    truth = np.column_stack([np.full(n, 1.0), rng.normal(0, 0.02, n), np.zeros(n),
                             rng.normal(0, 0.002, (n, 2)), rng.normal(0, 0.01, n)])
    est = [truth + rng.normal(0, 1, (n, 6)) * sd for sd in sds]
    if shared is not None:                 # an error estimates 0 and 1 have in common
        common = rng.normal(0, 1, (n, 6)) * shared
        est[0], est[1] = est[0] + common, est[1] + common
    return [_poses(e) for e in est]


def test_the_hat_recovers_each_estimates_own_noise():
    rng = np.random.default_rng(3)
    sds = np.array([[0.01, 0.005, 0.002, 1e-4, 2e-4, 3e-4],
                    [0.02, 0.002, 0.004, 3e-4, 1e-4, 2e-4],
                    [0.05, 0.004, 0.003, 8e-4, 8e-4, 1e-4]])
    sd = hat_sd(hat_variances(*_three(rng, 6000, sds)))
    assert sd.shape == (3, 6)
    np.testing.assert_allclose(sd, sds, rtol=0.1)


def test_an_error_two_estimates_share_is_counted_as_the_thirds():
    rng = np.random.default_rng(4)
    sds = np.full((3, 6), 1e-4)
    shared = np.array([0.01, 0, 0, 5e-4, 0, 0])
    sd = hat_sd(hat_variances(*_three(rng, 6000, sds, shared)))
    np.testing.assert_allclose(sd[2, [0, 3]], np.hypot(1e-4, shared[[0, 3]]), rtol=0.1)   # the third carries it
    np.testing.assert_allclose(sd[:2, [1, 2, 4, 5]], 1e-4, rtol=0.15)                     # the rest is unchanged


def test_an_unresolved_axis_is_nan_and_mismatched_inputs_are_refused():
    assert np.isnan(hat_sd(np.array([-1e-6, 4e-6]))[0]) and hat_sd(np.array([-1e-6, 4e-6]))[1] == pytest.approx(2e-3)
    T = _poses(np.zeros((5, 6)))
    with pytest.raises(ValueError, match="same pairs"):
        hat_variances(T, T, T[:4])


def test_honest_sigmas_cover_errors_against_a_noisy_reference_once_the_hats_reference_noise_is_added():
    rng = np.random.default_rng(5)
    own = np.array([0.004, 0.002, 0.001, 1e-4, 1e-4, 2e-4])       # the estimate's own error sd: its sigmas
    ref = np.array([0.02, 0.004, 0.006, 8e-4, 8e-4, 1e-4])        # the reference's, several times larger
    est, other, truth_ref = _three(rng, 4000, np.stack([own, 2 * own, ref]))
    err = pair_errors(est, truth_ref)                             # what an evaluation against the reference sees
    sig = np.tile(own, (len(err), 1))
    alone = (np.abs(err) < sig).mean(0)
    assert alone[:5].max() < 0.5 and alone[[0, 3, 4]].max() < 0.25    # the sigmas alone cannot cover it
    sd_ref = hat_sd(hat_variances(est, other, truth_ref))[2]
    inside = (np.abs(err) < with_reference(sig, sd_ref)).mean(0)
    np.testing.assert_allclose(inside, 0.683, atol=0.04)
    with pytest.raises(ValueError, match="reference_sd"):
        with_reference(sig, -ref)
    assert np.array_equal(with_reference(sig, np.full(6, np.nan)), sig)   # unresolved axes add nothing


def test_who_errs_reads_kitti_pose_files_in_the_cam0_frame(tmp_path):
    rng = np.random.default_rng(5)
    sds = np.array([[0.01] * 3 + [4e-4] * 3, [0.03] * 3 + [5e-4] * 3, [0.02] * 3 + [8e-4] * 3])
    rels = _three(rng, 4000, sds)
    Tr = np.eye(4)
    Tr[:3, :3] = euler_to_matrix(torch.tensor([[-np.pi / 2, 0.0, -np.pi / 2]], dtype=torch.float64)).numpy()[0]
    Tr[:3, 3] = [0.1, -0.05, 0.3]
    files = []
    for i, rel in enumerate(rels):
        f = tmp_path / f"{i}.txt"
        write_poses(f, cam_from_velo(chain(rel), Tr))
        files.append(f)
    sd = who_errs(files[2], files[0], files[1], Tr)     # ground truth last in, last out
    np.testing.assert_allclose(sd, sds, rtol=0.1)
