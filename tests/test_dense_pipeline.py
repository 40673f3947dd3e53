"""``vsplam dense`` and ``vsplam eval`` on a dense log: region growing, errors, and the
simulator demo end to end against its true surfaces."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vsplam.datasets.planes import DenseMap, PlaneRaster, PlaneSegment, plane_frame


def _square_plane(side: float) -> PlaneSegment:
    origin, axes = plane_frame([0.0, 0.0, 1.0], [0.0, 0.0, 0.0])
    square = np.array([[0, 0], [side, 0], [side, side], [0, side]], float)
    return PlaneSegment(0, [0, 0, 1], 0.0, origin, axes, (square,), [0, 1, 2], [0, 1, 2])


def test_region_growing_reaches_past_the_fused_cells() -> None:
    """A growing pass extends a plane's polygon by the margin around its covered cells."""
    from vsplam.backend.dense import grown_planes

    plane = _square_plane(1.0)
    cover = np.zeros((100, 100), np.uint16)
    cover[:, :50] = 2  # the left half is fused
    raster = PlaneRaster(0, 0.01, (0.0, 0.0), np.zeros((100, 100, 3), np.uint8), cover)
    dense = DenseMap(0, (plane,), (raster,))
    (grown,) = grown_planes(dense, margin_cells=20)
    uv = np.concatenate(grown.polygons)
    assert uv.min() == pytest.approx(-0.2, abs=0.02) and uv.max() == pytest.approx(1.2, abs=0.02)
    assert grown.area > plane.area * 1.5
    (same,) = grown_planes(DenseMap(0, (plane,)), margin_cells=20)  # no raster: unchanged
    assert same is plane


def test_dense_refuses_what_is_not_a_run(tmp_path: Path, capsys) -> None:
    from vsplam.tools.cli import main

    sim = tmp_path / "sim.mcap"
    argv = ["sim", "demo", "--trajectory", "circle", "--radius", "2", "--duration", "0.2"]
    assert main([*argv, "--fps", "5", "-o", str(sim)]) == 0
    capsys.readouterr()
    out = tmp_path / "d.mcap"
    assert main(["dense", str(sim), "--images", str(sim), "-o", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "not an output log of `vsplam run`" in err[0]
    assert not out.exists()


@pytest.mark.slow
def test_demo_dense_map_matches_the_true_surfaces(tmp_path: Path) -> None:
    """The demo log through run, dense and eval: planes within 2 degrees and 2 cm of the
    walls and the floor, dense points within 1 cm (median) of the true surfaces, 80% of the
    seen surface within 2 cm, and the dense step within 1 s per keyframe."""
    from vsplam.datasets.log import topics
    from vsplam.datasets.log.access import read_dense_map
    from vsplam.datasets.log.reader import LogReader
    from vsplam.datasets.sim.specs import TrajectorySpec, simulate_from_specs
    from vsplam.tools.dense import dense_from_run
    from vsplam.tools.dense_eval import evaluate_dense
    from vsplam.tools.run import run_log

    sim, run, dense = tmp_path / "sim.mcap", tmp_path / "run.mcap", tmp_path / "dense.mcap"
    simulate_from_specs("demo", TrajectorySpec("circle", radius=2.0, duration=10.0), sim)
    report = run_log(sim, run, dense=True)  # vsplam run --dense: the planes in the run log
    assert report.dense is not None and len(report.dense.planes) >= 3
    with LogReader(run) as r:
        back = read_dense_map(r)
        assert [p.id for p in back.planes] == [p.id for p in report.dense.planes]
        np.testing.assert_array_equal(back.points, report.dense.points)
        assert r.schema_of(topics.SLAM_PLANES) and r.schema_of(topics.SLAM_DENSE_CLOUD)
    rep = dense_from_run(run, dense)
    assert (rep.plane_seconds + rep.dense_seconds) / rep.keyframes < 1.0
    ev = evaluate_dense(dense, sim)
    ev_run = evaluate_dense(run, sim)  # the run --dense log is evaluated as it is
    assert ev_run.accuracy_median_m == pytest.approx(ev.accuracy_median_m, rel=0.2)
    names = {p.surface for p in ev.planes}
    assert {"floor0", "wall1", "wall2"} <= names
    assert np.median([p.normal_deg for p in ev.planes]) <= 2.0
    assert max(abs(p.offset_m) for p in ev.planes) <= 0.02
    assert ev.accuracy_median_m <= 0.01
    assert dict(ev.completeness)[0.02] >= 0.8  # the target (measured 0.802)
