"""The evaluation's figures: frames bounded by the ground truth, legends that say t_rel and who left the frame,
errors against only the scored lengths on a log axis, a sentence where no segment exists."""

from __future__ import annotations

import numpy as np

from transfusionodom.evaluation import plots
from transfusionodom.evaluation.evaluate import perturb_poses
from transfusionodom.evaluation.metrics import sequence_errors


def _drive(n=300, step=1.0):
    """A straight drive along z with a gentle left turn (cam0 x-z top view), ``step`` metres a frame."""
    P = np.tile(np.eye(4), (n, 1, 1))
    yaw = np.linspace(0, 0.6, n)
    P[:, 0, 3] = np.cumsum(np.sin(yaw)) * step
    P[:, 2, 3] = np.cumsum(np.cos(yaw)) * step
    return P


def test_the_frame_is_the_ground_truth_plus_a_margin_and_a_runaway_is_named_with_its_end_error():
    G = _drive()
    good = perturb_poses(G, seed=1)
    away = G.copy()
    away[:, 0, 3] -= np.linspace(0, 2000, len(G))           # the strapdown that runs to -2000 m
    (x0, x1), (z0, z1) = plots.frame_bounds(G)
    gx, gz = G[:, 0, 3], G[:, 2, 3]
    assert x0 < gx.min() and x1 > gx.max() and z0 < gz.min() and z1 > gz.max()
    assert x1 - x0 < 2 * max(np.ptp(gx), np.ptp(gz))          # not stretched to the runaway
    loaded = {"good": (good, None), "imu": (away, None)}
    errors = {n: sequence_errors(G, P) for n, (P, _) in loaded.items()}
    labels = plots.trajectory_labels(G, loaded, errors, plots.frame_bounds(G))
    assert labels["good"].startswith("good: t_rel ") and "leaves the frame" not in labels["good"]
    assert "leaves the frame, end error 2000 m" in labels["imu"]


def test_a_short_drive_is_labelled_by_ate_and_its_length_figure_is_a_sentence(tmp_path):
    G = _drive(n=40)                                           # 40 m: no 100 m segment
    e = sequence_errors(G, perturb_poses(G, seed=2))
    labels = plots.trajectory_labels(G, {"m": (G, None)}, {"m": e}, plots.frame_bounds(G))
    assert labels["m"].startswith("m: ATE ")
    assert plots.scored_lengths({"m": [e]}) == []
    fig = plots._length_figure({"m": [e]}, {"m": "C0"}, "Sequence 00")
    assert not fig.axes and "no segment scored" in fig.texts[0].get_text()


def test_errors_against_length_use_a_log_axis_and_only_the_scored_lengths(tmp_path):
    G = _drive(n=330)                                          # ~330 m: segments of 100, 200, 300 m only
    e = sequence_errors(G, perturb_poses(G, seed=3))
    assert plots.scored_lengths({"m": [e]}) == [100.0, 200.0, 300.0]
    fig = plots._length_figure({"m": [e]}, {"m": "C0"}, "Sequence 00")
    for ax in fig.axes:
        assert ax.get_yscale() == "log"
        assert list(ax.get_xticks()) == [100.0, 200.0, 300.0]
    written = plots.write_plots(tmp_path, {"00": G}, {"m": {"00": (perturb_poses(G, seed=3), None)}},
                                {"m": {"00": e}})
    assert {p.name for p in written} >= {"00_trajectory.png", "00_errors_vs_length.png", "all_errors_vs_length.png"}
    assert all(p.stat().st_size > 0 for p in written)


def test_the_lidar_attention_overlay_lets_the_scene_show_where_attention_is_low():
    from matplotlib.figure import Figure

    from transfusionodom.interpret.plots import attention_layer

    values = np.array([[0.0, 1.0], [0.25, 0.5]])
    ax = Figure().add_subplot()
    attention_layer(ax, values, (4, 8), (2, 2))
    rgba = ax.get_images()[-1].get_array()
    assert rgba.shape == (4, 8, 4)
    assert rgba[0, 0, 3] == 0.0 and np.isclose(rgba[0, 7, 3], 0.8)      # clear at the least, 80 % at the most
    assert np.isclose(rgba[3, 1, 3], 0.2) and np.isclose(rgba[3, 6, 3], 0.4)
