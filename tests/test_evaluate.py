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
