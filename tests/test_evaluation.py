"""Metrics on hand-computed cases, failures as misses, plots, and the `inloc evaluate` command."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from inloc.cli import main
from inloc.config import EvalConfig, get_config
from inloc.datasets.results import write_results
from inloc.errors import InLocError
from inloc.evaluation import evaluate, format_table
from inloc.evaluation.plots import plot_recall_curves
from inloc.geometry import Pose


def perturbed(ref: Pose, dist_m: float, deg: float) -> Pose:
    """``ref`` with its centre moved by dist_m (along x) and rotated by deg (about y)."""
    R = ref.R @ Rotation.from_euler("y", deg, degrees=True).as_matrix()
    return Pose.from_center(R, ref.center + [dist_m, 0.0, 0.0])


@pytest.fixture
def case():
    rng = np.random.default_rng(0)
    ref = {f"q{i}": Pose(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3)) for i in range(1, 6)}
    est = {
        "q1": ref["q1"],
        "q2": perturbed(ref["q2"], 0.30, 2.0),
        "q3": perturbed(ref["q3"], 0.10, 12.0),
        "q4": perturbed(ref["q4"], 0.04, 4.0),
        "q5": None,
        "extra": ref["q1"],
    }
    floors = {"q1": "A", "q2": "A", "q3": "B", "q4": "B", "q5": "B"}
    return est, ref, floors


def test_hand_computed_recall_and_medians(case):
    est, ref, floors = case
    rep = evaluate(est, ref, floors, EvalConfig())
    rows = {r.name: r for r in rep.rows}
    assert rows["q2"].position_m == pytest.approx(0.30) and rows["q2"].rotation_deg == pytest.approx(2.0)
    assert not rows["q5"].localized and np.isinf(rows["q5"].position_m)
    s = rep.overall
    assert (s.n, s.n_localized) == (5, 4) and rep.n_extra == 1
    # q1 (0, 0), q4 (0.04, 4) are within 0.25 m / 10 deg; q2 (0.3, 2) joins at 0.5 m; q3 fails on angle
    assert s.recall[(0.25, 10.0)] == pytest.approx(2 / 5)
    assert s.recall[(0.5, 10.0)] == pytest.approx(3 / 5)
    assert s.recall[(1.0, 10.0)] == pytest.approx(3 / 5)
    assert s.recall[(0.05, 5.0)] == pytest.approx(2 / 5)
    # medians: failure = inf -> [0, .04, .1, .3, inf] -> 0.1; localized only [0, .04, .1, .3] -> 0.07
    assert s.median_position_m == pytest.approx(0.10)
    assert s.median_position_m_localized == pytest.approx(0.07)
    assert s.median_rotation_deg == pytest.approx(4.0)
    assert s.median_rotation_deg_localized == pytest.approx(3.0)
    # per floor
    a, b = rep.groups["A"], rep.groups["B"]
    assert list(rep.groups) == ["all", "A", "B"]
    assert a.n == 2 and a.recall[(0.25, 10.0)] == pytest.approx(0.5) and a.recall[(0.5, 10.0)] == 1.0
    assert b.n == 3 and b.recall[(0.25, 10.0)] == pytest.approx(1 / 3) and b.n_localized == 2
    assert b.median_position_m == pytest.approx(0.10)  # [0.04, 0.1, inf]
    # curve: recall(d) at 10 deg, over 0..2 m
    assert s.curve_m[0] == 0 and s.curve_m[-1] == pytest.approx(2.0)
    assert s.curve_recall[0] == pytest.approx(1 / 5) and s.curve_recall[-1] == pytest.approx(3 / 5)
    assert np.all(np.diff(s.curve_recall) >= 0)
    i = np.searchsorted(s.curve_m, 0.05)
    assert s.curve_recall[i] == pytest.approx(2 / 5)


def test_missing_estimates_are_failures_not_dropped(case):
    _, ref, _ = case
    rep = evaluate({}, ref, None, EvalConfig())
    assert rep.overall.n == 5 and rep.overall.n_localized == 0
    assert all(v == 0 for v in rep.overall.recall.values())
    assert np.isinf(rep.overall.median_position_m) and np.isnan(rep.overall.median_position_m_localized)
    assert list(rep.groups) == ["all"]
    with pytest.raises(InLocError):
        evaluate({}, {}, None, EvalConfig())


def test_more_than_half_failed_gives_infinite_median(case):
    est, ref, _ = case
    rep = evaluate({"q1": est["q1"], "q2": est["q2"]}, ref)
    assert np.isinf(rep.overall.median_position_m)
    assert rep.overall.median_position_m_localized == pytest.approx(0.15)


def test_config_thresholds_are_used(case):
    est, ref, _ = case
    cfg = get_config("default").replace(**{"evaluation.thresholds_m": (0.35,), "evaluation.threshold_deg": 3.0})
    rep = evaluate(est, ref, None, cfg.evaluation)
    assert rep.thresholds == [(0.35, 3.0), (0.05, 5.0)]
    assert rep.overall.recall[(0.35, 3.0)] == pytest.approx(2 / 5)  # q1 and q2; q4 has 4 deg


def test_format_table_and_plot(case, tmp_path):
    est, ref, floors = case
    rep = evaluate(est, ref, floors)
    txt = format_table(rep)
    lines = txt.splitlines()
    assert lines[0].split()[:3] == ["group", "n", "loc%"]
    all_row = lines[1].split()
    assert all_row[:7] == ["all", "5", "80.0", "40.0", "60.0", "60.0", "40.0"]
    assert "10.0cm" in all_row and "1 estimate(s) not in the reference" in txt
    out = plot_recall_curves({"m1": rep, "m2": evaluate({}, ref, floors)}, tmp_path / "c.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000


def test_cli_evaluate_with_layout_folder(case, tmp_path, capsys):
    est, ref, floors = case
    write_results(tmp_path / "R.txt", {k: v for k, v in est.items() if v is not None})
    (tmp_path / "D/query").mkdir(parents=True)
    write_results(tmp_path / "D/query/reference_poses.txt", ref)
    (tmp_path / "D/query/floors.txt").write_text("".join(f"{k} {v}\n" for k, v in floors.items()))
    rc = main(
        [
            "evaluate",
            "--results",
            str(tmp_path / "R.txt"),
            "--reference",
            str(tmp_path / "D"),
            "--plot",
            str(tmp_path / "p.png"),
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0 and (tmp_path / "p.png").is_file()
    rows = {ln.split()[0]: ln.split() for ln in out.splitlines() if ln.split()}
    assert rows["all"][1:4] == ["5", "80.0", "40.0"] and rows["A"][1] == "2" and rows["B"][1] == "3"
    # a results-format reference file, with a separate floors file
    rc = main(
        [
            "evaluate",
            "--results",
            str(tmp_path / "R.txt"),
            "--reference",
            str(tmp_path / "D/query/reference_poses.txt"),
            "--floors",
            str(tmp_path / "D/query/floors.txt"),
        ]
    )
    assert rc == 0 and "B " in capsys.readouterr().out
    # bad input -> clean error, exit code 2
    rc = main(["evaluate", "--results", str(tmp_path / "none.txt"), "--reference", str(tmp_path / "D")])
    assert rc == 2 and "none.txt" in capsys.readouterr().err


def test_cli_evaluate_with_rgbd_frames_reference(tmp_path, capsys):
    """Reference = an RGB-D frames folder: colour-camera poses (7-Scenes Kinect calibration)."""
    import cv2

    from inloc.datasets import rgbd_frames as rf
    from inloc.datasets.imageio import write_rgb

    rng = np.random.default_rng(1)
    fd = tmp_path / "S/frames"
    fd.mkdir(parents=True)
    np.savetxt(tmp_path / "S/camera-intrinsics.txt", rf.SEVEN_SCENES_KINECT.depth_camera.K)
    depth_poses = {}
    for i in range(4):
        write_rgb(fd / f"frame-{i:06d}.color.jpg", np.zeros((480, 640, 3), np.uint8))
        cv2.imwrite(str(fd / f"frame-{i:06d}.depth.png"), np.full((480, 640), 1500, np.uint16))
        p = Pose(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))
        np.savetxt(fd / f"frame-{i:06d}.pose.txt", p.cam_to_world())
        depth_poses[f"frame-{i:06d}.color.jpg"] = p
    d2c = rf.SEVEN_SCENES_KINECT.depth_to_color
    est = {k: d2c @ p for k, p in depth_poses.items() if k != "frame-000003.color.jpg"}
    write_results(tmp_path / "R.txt", est)
    args = ["evaluate", "--results", str(tmp_path / "R.txt"), "--reference", str(tmp_path / "S"), "--frames", "1:4"]
    assert main(args) == 2  # no calibration named: refused, not the 7-Scenes one guessed
    assert "colour intrinsics" in capsys.readouterr().err
    rc = main([*args, "--camera", "7scenes"])
    rows = {ln.split()[0]: ln.split() for ln in capsys.readouterr().out.splitlines() if ln.split()}
    # frames 1, 2 exact (colour poses), 3 missing -> failure; frame 0 outside the range is ignored
    assert rc == 0 and rows["all"][1:4] == ["3", "66.7", "66.7"]
