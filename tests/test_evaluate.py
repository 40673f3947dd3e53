"""``Evaluation``: typed per-segment results, serialised as metrics.json and printed as text.

Built by hand (no run needed); ``vsplam eval`` end to end is in test_cli.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vsplam.datasets.errors import InputError
from vsplam.datasets.poses import Sim3
from vsplam.tools.evaluate import (
    Alignment,
    AteFigures,
    Evaluation,
    MapEval,
    MapTruth,
    RpeEval,
    RpeUnit,
    SegmentEval,
    WholeRunEval,
    evaluate,
    format_eval,
)


def _segment(name: str, poses: int, rmse: float, rpe_metre_error: str | None = None) -> SegmentEval:
    return SegmentEval(
        name,
        poses,
        ate=AteFigures(rmse, 0.9 * rmse, 0.8 * rmse, 0.1 * rmse, 3 * rmse),
        alignment=Sim3(2.5, np.eye(3), np.zeros(3)),
        errors=np.full(poses, rmse),
        rpe_per_frame=RpeEval(1, RpeUnit.FRAMES, 0.001, 0.02),
        rpe_per_metre=RpeEval(1.0, RpeUnit.METRES, error=rpe_metre_error)
        if rpe_metre_error
        else RpeEval(1.0, RpeUnit.METRES, 0.004, 0.1),
        scale_drift=None if rpe_metre_error else (0.99, 1.01),
        gt_path_m=2.0,
    )


def _evaluation(**kw) -> Evaluation:
    segments = (
        _segment("map0", 40, 0.01),
        SegmentEval("map1", 2, error="only 2 poses associate with the ground truth"),
        _segment("map2", 60, 0.02, rpe_metre_error="no pose pairs 1.0 m apart"),
    )
    base = dict(
        run=Path("run.mcap"),
        gt=Path("sim.mcap"),
        align=Alignment.SIM3,
        frames=120,
        tracked=102,
        breaks=2,
        segments=segments,
        q1=0.8,
        q2=40.0,
        q3=100.0,
        whole=WholeRunEval(3, 100, 0.017, 0.06),
        map=MapEval(MapTruth.WORLD, 500, 0.01, 0.05, 0.2, 0.05, 1000),
    )
    return Evaluation(**{**base, **kw})


def test_the_alignment_compares_equal_to_its_name() -> None:
    assert Alignment("sim3") is Alignment.SIM3 and Alignment.SE3 == "se3"
    assert f"{Alignment.NONE}" == "none" and f"{RpeUnit.METRES}" == "m"


def test_the_main_segment_has_the_most_poses() -> None:
    ev = _evaluation()
    assert ev.main is not None and ev.main.name == "map2"
    assert [s.name for s in ev.evaluated] == ["map0", "map2"]
    assert ev.segment("map1").error is not None
    with pytest.raises(KeyError):
        ev.segment("map9")
    assert _evaluation(segments=()).main is None


def test_metrics_json_keys_per_segment_whole_run_and_map() -> None:
    d = _evaluation().to_dict()
    assert d["align"] == "sim3" and d["tracked_fraction"] == pytest.approx(0.85)
    assert list(d["segments"]) == ["map0", "map1", "map2"]
    assert list(d["segments"]["map0"]) == [
        "poses",
        "ate_rmse",
        "ate_mean",
        "ate_median",
        "ate_std",
        "ate_max",
        "scale",
        "rpe_1frames_trans_rmse",
        "rpe_1frames_rot_rmse_deg",
        "rpe_1m_trans_rmse",
        "rpe_1m_rot_rmse_deg",
        "scale_drift_min",
        "scale_drift_max",
        "gt_path_m",
    ]
    assert d["segments"]["map0"]["scale"] == 2.5
    assert d["segments"]["map1"] == {
        "poses": 2,
        "error": "only 2 poses associate with the ground truth",
    }
    map2 = d["segments"]["map2"]
    assert map2["rpe_1m"] == "no pose pairs 1.0 m apart" and "scale_drift_min" not in map2
    assert d["whole_run"] == {"segments": 3, "poses": 100, "ate_rmse": 0.017, "ate_max": 0.06}
    assert d["map"] == {
        "points": 500,
        "accuracy_median_m": 0.01,
        "accuracy_p90_m": 0.05,
        "completeness": 0.2,
        "tau_m": 0.05,
        "truth_samples": 1000,
    }
    depth = MapEval(MapTruth.DEPTH, 500, 0.01, 0.05, 0.2, 0.05, 7000).to_dict()
    assert list(depth) == [
        "points",
        "truth",
        "truth_points",
        "accuracy_median_m",
        "accuracy_p90_m",
        "completeness",
        "tau_m",
    ]
    assert depth["truth"] == "depth images fused with GT poses"
    empty = _evaluation(whole=None, map=None).to_dict()
    assert empty["whole_run"] == {} and empty["map"] == {}


def test_format_eval_prints_every_segment_the_whole_run_and_the_map() -> None:
    text = format_eval(_evaluation())
    assert text.splitlines() == [
        "run.mcap against sim.mcap (alignment sim3)",
        "  frames 120, tracked 102 (85.0%), breaks 2",
        "  map0: 40 poses, ATE rmse 1.00 cm (median 0.80, max 3.00), 0.50% of the 2.00 m path",
        "      RPE per frame 1.00 mm / 0.020 deg",
        "  map1: 2 poses: only 2 poses associate with the ground truth",
        "  map2: 60 poses, ATE rmse 2.00 cm (median 1.60, max 6.00), 1.00% of the 2.00 m path",
        "      RPE per frame 1.00 mm / 0.020 deg",
        "  whole run (3 segments, each aligned): ATE rmse 1.70 cm over 100 poses",
        "  Q1 0.800   Q2 40.0 frames   Q3 100.0 px",
        "  map (world surfaces): 500 points, accuracy median 1.0 cm, p90 5.0 cm, "
        "completeness 0.200 (tau 0.05 m)",
    ]
    one = format_eval(_evaluation(whole=WholeRunEval(1, 40, 0.01, 0.03), map=None))
    assert "whole run" not in one and "map (" not in one


def test_an_unknown_alignment_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="unknown alignment 'affine'; valid: sim3, se3"):
        evaluate(tmp_path / "run.mcap", tmp_path / "gt.mcap", "affine")


# ------------------------------------------------------------ a reference trajectory file
def _run_with_poses(path: Path, noise_m: float, refined_noise_m: float | None = None) -> Path:
    """A run log of the map-input scene (tests/test_map_inputs.py): its map snapshot, and
    /slam/pose at every ground-truth time, the true poses in the map frame moved by
    ``noise_m`` (a fixed pattern, so the ATE is known to be nonzero); with
    ``refined_noise_m``, /slam/pose_refined too, moved by that much."""
    from test_map_inputs import S_TRUE, _scene, _snapshot, _write_run_log

    from vsplam.datasets.log import messages, topics
    from vsplam.datasets.log.reader import LogReader
    from vsplam.datasets.log.writer import LogWriter

    t, T, _, _ = _scene()
    est = S_TRUE.inverse().apply_to_poses(T)
    est[:, :3, 3] += (
        noise_m * np.c_[np.sin(np.arange(len(t))), np.cos(3 * np.arange(len(t))), 0 * t]
    )
    snap_log = _write_run_log(path.with_suffix(".snap.mcap"), _snapshot())
    with LogReader(snap_log) as r, LogWriter(path, metadata=dict(r.metadata)) as w:
        for m in r.messages():
            w.write(m.topic, m.message, m.log_time_ns)
        for tk, Tk in zip(t, est, strict=True):
            w.write(
                topics.SLAM_POSE, messages.pose_in_frame(int(tk), Tk, topics.MAP_FRAME), int(tk)
            )
        if refined_noise_m is not None:
            ref = S_TRUE.inverse().apply_to_poses(T)
            ref[:, :3, 3] += refined_noise_m * np.c_[np.cos(np.arange(len(t))), 0 * t, 0 * t]
            for tk, Tk in zip(t, ref, strict=True):
                msg = messages.pose_in_frame(int(tk), Tk, topics.MAP_FRAME)
                w.write(topics.SLAM_POSE_REFINED, msg, int(tk))
    return path


def test_a_tum_reference_replaces_the_logs_poses_and_the_map_keeps_the_logs_truth(
    tmp_path: Path,
) -> None:
    """The poses are compared with the TUM file (here the truth seen from another world
    frame, with 2 cm of error added: the ATE is that error's), the map with the log's world in
    the log's frame (its figures are the log-only evaluation's)."""
    from test_map_inputs import _scene, _write_sim_log

    from vsplam.datasets.exporters import format_tum
    from vsplam.datasets.log import topics
    from vsplam.datasets.log.reader import LogReader
    from vsplam.datasets.metrics import ate
    from vsplam.datasets.trajectory import Trajectory
    from vsplam.tools.evaluate import run_segments

    sim = _write_sim_log(tmp_path / "sim.mcap")
    run_log = _run_with_poses(tmp_path / "run.mcap", 0.001)
    t, T, _, _ = _scene()
    own = evaluate(run_log, sim)
    same = tmp_path / "same.tum"
    same.write_text(format_tum(Trajectory(t, T)))
    ev = evaluate(run_log, sim, gt_file=same)
    assert ev.gt == same and ev.gt_log == sim
    assert ev.main.ate.rmse == pytest.approx(own.main.ate.rmse, abs=1e-6)
    assert ev.map is not None and ev.map.accuracy_median_m == pytest.approx(
        own.map.accuracy_median_m
    )

    frame = Sim3(1.0, _rotation_z(0.8), np.array([3.0, -1.0, 0.2]))  # another world frame
    ref_T = frame.apply_to_poses(T)
    ref_T[:, :3, 3] += 0.02 * np.c_[np.cos(2 * np.arange(len(t))), 0 * t, np.sin(np.arange(len(t)))]
    ref = Trajectory(t, ref_T)
    other = tmp_path / "other.tum"
    other.write_text(format_tum(ref))
    with_file = evaluate(run_log, sim, gt_file=other)
    with LogReader(run_log) as r:
        est = run_segments(r)[topics.MAP_FRAME]
    assert with_file.main.ate.rmse == pytest.approx(ate(est, ref, "sim3").rmse, rel=1e-6)
    assert with_file.main.ate.rmse > 2 * own.main.ate.rmse
    assert with_file.map.accuracy_median_m == pytest.approx(own.map.accuracy_median_m)
    alone = evaluate(run_log, None, gt_file=other)
    assert alone.map is None and alone.gt_log is None
    assert alone.main.ate.rmse == pytest.approx(with_file.main.ate.rmse)
    assert alone.to_dict()["ground_truth"] == str(other)


def test_the_refined_poses_by_default_the_online_ones_on_request(tmp_path: Path, capsys) -> None:
    from test_map_inputs import _write_sim_log

    from vsplam.datasets.log import topics
    from vsplam.tools.cli import main

    sim = _write_sim_log(tmp_path / "sim.mcap")
    run_log = _run_with_poses(tmp_path / "run.mcap", 0.02, refined_noise_m=0.002)
    default = evaluate(run_log, sim)
    online = evaluate(run_log, sim, pose_topic=topics.SLAM_POSE)
    assert default.pose_topic == topics.SLAM_POSE_REFINED and online.pose_topic == topics.SLAM_POSE
    assert 0 < default.main.ate.rmse < 0.2 * online.main.ate.rmse  # 2 mm against 2 cm
    assert online.to_dict()["poses"] == topics.SLAM_POSE
    with pytest.raises(InputError, match="unknown pose topic"):
        evaluate(run_log, sim, pose_topic="/slam/pose_smoothed")
    only_online = _run_with_poses(tmp_path / "online.mcap", 0.02)
    assert evaluate(only_online, sim).pose_topic == topics.SLAM_POSE
    with pytest.raises(InputError, match=r"no estimated poses \(/slam/pose_refined\)"):
        evaluate(only_online, sim, pose_topic=topics.SLAM_POSE_REFINED)
    assert main(["eval", str(run_log), "--gt", str(sim), "--poses", "online"]) == 0
    out = capsys.readouterr().out
    assert "poses /slam/pose)" in out and f"ATE rmse {100 * online.main.ate.rmse:.2f} cm" in out


def test_a_missing_or_empty_reference_is_an_input_error(tmp_path: Path) -> None:
    run_log = _run_with_poses(tmp_path / "run.mcap", 0.0)
    with pytest.raises(InputError, match="no ground truth: give"):
        evaluate(run_log, None)
    empty = tmp_path / "empty.tum"
    empty.write_text("# timestamp tx ty tz qx qy qz qw\n")
    with pytest.raises(InputError, match="no poses in the trajectory file") as info:
        evaluate(run_log, None, gt_file=empty)
    assert str(empty) in str(info.value)
    with pytest.raises(InputError, match="trajectory file not found"):
        evaluate(run_log, None, gt_file=tmp_path / "nope.tum")


def _rotation_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
