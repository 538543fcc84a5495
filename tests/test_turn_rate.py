"""The calibration's turn term: rotation sigmas that grow with the pair's yaw (transfusionodom.uncertainty.turn_rate)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from transfusionodom.uncertainty.calibration import Calibration, fit_calibration
from transfusionodom.config import load_config
from transfusionodom.uncertainty.turn_rate import fit_turn_scale, pair_yaw, turn_var, turning_sequences

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "tiny.yaml"


def _turning_errors(rng, n=6000, kappa=(0.0, 0.0, 0.0, 1e-3, 0.0, 3e-3), level=1.0):
    """Pairs of which 30 % turn (yaw sd 30 mrad), map sigmas, and errors of variance level * map^2 + (kappa psi)^2."""
    yaw = rng.normal(0, 0.03, n) * (rng.random(n) < 0.3)                  # 30 % of the pairs turn
    sig = np.exp(rng.normal(0, 0.2, size=(n, 6))) * np.array([3e-3, 1e-3, 1e-3, 4e-5, 4e-5, 5e-5])
    var = level * sig ** 2 + turn_var(kappa, yaw)
    return rng.normal(size=(n, 6)) * np.sqrt(var), sig, yaw


def test_fit_recovers_a_known_turn_scale_whatever_the_level():
    rng = np.random.default_rng(3)
    kappa = np.array([0.0, 0.0, 0.0, 1e-3, 0.0, 3e-3])
    e, sig, yaw = _turning_errors(rng, kappa=kappa, level=0.6)             # training pairs: a lower level
    k = fit_turn_scale(e, sig ** 2, yaw, axes=[3, 4, 5])
    assert k[:3].tolist() == [0.0, 0.0, 0.0]                              # not asked for
    assert k[3] == pytest.approx(1e-3, rel=0.15) and k[5] == pytest.approx(3e-3, rel=0.08)
    assert k[4] < 2e-4                                                   # pitch's errors do not grow with the yaw
    assert np.all(fit_turn_scale(e, sig ** 2, np.zeros_like(yaw), axes=[3, 4, 5]) == 0)   # no turns: nothing to fit
    with pytest.raises(ValueError, match="yaw"):
        fit_turn_scale(e, sig ** 2, yaw[:10], axes=[5])


def test_the_map_is_fitted_to_what_the_turn_term_leaves():
    """A validation set with turns: with the term's variance taken out the map is right, and the
    calibrated sigmas (map + term) cover the errors; without it the map also widens the straight pairs."""
    rng = np.random.default_rng(4)
    kappa = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 3e-3])
    e, sig, yaw = _turning_errors(rng, kappa=kappa)
    u = turn_var(kappa, yaw)
    plain = fit_calibration(e, sig, "isotonic")
    apart = fit_calibration(e, sig, "isotonic", explained=u)
    lo, hi = apart.factors()[5]
    assert 0.9 < lo <= hi < 1.1                                           # the map alone: about the identity
    assert plain.factors()[5][0] > 1.15                                   # counted the turns into every pair
    apart.turn_scale = kappa.tolist()
    s = 2 * np.log(sig)
    with pytest.raises(ValueError, match="yaw"):
        apart.apply_log_var(s)
    cal = apart.apply_log_var(s, yaw=yaw)
    assert np.allclose(np.exp(cal), np.exp(apart.apply_log_var(s, yaw=np.zeros_like(yaw))) + u)   # exactly map + term
    z = e[:, 5] / np.exp(0.5 * cal[:, 5])
    turning = np.abs(yaw) > 0.02
    assert abs(np.mean(z[turning] ** 2) - 1) < 0.15 and abs(np.mean(z[~turning] ** 2) - 1) < 0.1
    assert np.mean(np.abs(z) <= 3) > 0.99
    # the ICP score is fitted to what is left as well
    icp = sig * np.exp(rng.normal(0, 0.1, size=sig.shape))
    with_icp = fit_calibration(e, sig, "isotonic", icp_sigmas=icp, explained=u)
    assert 0.85 < np.exp(0.5 * (with_icp.apply_log_var(s, icp) - s))[:, 5].mean() < 1.15
    # torch in, torch out; the dict round-trips; bad entries are refused
    t = apart.apply_log_var(torch.as_tensor(s[:5]), yaw=torch.as_tensor(yaw[:5]))
    assert torch.allclose(t, torch.as_tensor(cal[:5]))
    back = Calibration.from_dict(apart.to_dict())
    assert back.turn_scale == apart.turn_scale and back.needs_yaw and not Calibration(turn_scale=[0] * 6).is_identity
    for bad in ([1, 2], [0, 0, 0, 0, 0, -1], [0, 0, 0, 0, 0, float("nan")]):
        with pytest.raises(ValueError, match="turn_scale"):
            Calibration.from_dict(dict(apart.to_dict(), turn_scale=bad))


def _yaw_poses(yaws):
    c, s = np.cos(np.cumsum(np.r_[0.0, yaws])), np.sin(np.cumsum(np.r_[0.0, yaws]))
    P = np.tile(np.eye(4), (len(c), 1, 1))
    P[:, 0, 0], P[:, 0, 1], P[:, 1, 0], P[:, 1, 1] = c, -s, s, c
    return P


def test_pair_yaw_and_the_most_turning_sequences_are_chosen():
    P = _yaw_poses([0.01, -0.03, 0.02])
    assert np.allclose(pair_yaw(np.linalg.inv(P[:-1]) @ P[1:]), [0.01, -0.03, 0.02])

    class Pairs(list):
        def __init__(self, name, yaw, n):
            super().__init__(range(n))
            self.seqs = {name: SimpleNamespace(poses=_yaw_poses(np.full(n, yaw)))}

    parts = [Pairs("a", 0.001, 300), Pairs("b", 0.02, 300), Pairs("c", -0.01, 300), Pairs("d", 0.0, 300)]
    cat = SimpleNamespace(datasets=parts)
    assert [list(d.seqs)[0] for d in turning_sequences(cat, 500)] == ["b", "c"]
    assert [list(d.seqs)[0] for d in turning_sequences(cat, 1)] == ["b"]
    assert turning_sequences(cat, 0) == [] and turning_sequences(None, 100) == []


def test_predict_writes_sigmas_with_the_turn_term():
    from transfusionodom.interpret.uncertainty import read_sigmas
    from transfusionodom.inference.predict import uncertainty_texts

    P = _yaw_poses([0.0, 0.04, -0.02])
    rel = np.linalg.inv(P[:-1]) @ P[1:]
    s_raw = np.log(np.full((3, 6), 1e-4))
    cal = Calibration(turn_scale=[0.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    texts = uncertainty_texts("00", rel, s_raw, cal)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "00_sigma.txt"
        f.write_text(texts["00_sigma.txt"])
        sig = read_sigmas(f)
    assert np.allclose(sig[:, :5], 1e-2, rtol=1e-5)
    assert np.allclose(sig[:, 5], np.sqrt(1e-4 + (0.5 * np.array([0.0, 0.04, -0.02])) ** 2), rtol=1e-5)


def test_config_validates_the_turn_keys_and_the_planner_pays_for_the_pairs():
    from transfusionodom.errors import UserError
    from transfusionodom.experiments.cases import validation_cost_s

    cfg = load_config(TINY)
    assert cfg.calibration.turn_axes == ["roll", "pitch", "yaw"] and cfg.calibration.turn_pairs == 800
    assert load_config(TINY, ["calibration.turn_axes=[]"]).calibration.turn_axes == []
    for bad in ("calibration.turn_axes=[heading]", "calibration.turn_axes=[yaw,yaw]", "calibration.turn_pairs=-1"):
        with pytest.raises(UserError, match="calibration"):
            load_config(TINY, [bad])
    data = SimpleNamespace(val_pairs=[0] * 399)
    data.val = type("W", (list,), {"window": 8})([0] * 49)
    base = validation_cost_s(data, 1.2, 32, 4, calibrated=2)
    assert validation_cost_s(data, 1.2, 32, 4, calibrated=2, turn_pairs=1200) == pytest.approx(base + 2 * 1200 * 1.2 / 96)
