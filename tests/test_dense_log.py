"""The dense planar map in logs (/slam/planes, /slam/dense_cloud, /slam/plane_map), read back
exactly, and exported as PLY."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion

from vsplam.datasets import exporters
from vsplam.datasets.errors import LogError
from vsplam.datasets.log import messages, schemas, topics
from vsplam.datasets.log.access import read_dense_map
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.planes import DenseMap, PlaneRaster, PlaneSegment, plane_frame
from vsplam.tools.cli import main
from vsplam.tools.export import export_log_files

T_NS = 1_234_567_890


def _normal_that_renormalises(rng: np.random.Generator) -> np.ndarray:
    """A normal whose PlaneSegment normal moves by a bit when PlaneSegment normalises it again
    (the case an exact round trip has to survive)."""

    def unit(v: np.ndarray) -> np.ndarray:
        return PlaneSegment(0, v, 0.0, np.zeros(3), np.eye(3, 2), (), [], []).normal

    for _ in range(1000):
        raw = rng.normal(size=3)
        if not np.array_equal(unit(raw), unit(unit(raw))):
            return raw
    raise AssertionError("no such normal found")


def dense_map(metres_per_unit: float | None = 0.25) -> DenseMap:
    """Two planes: plane 3 (a floor-like plane) with an L-shaped and a square polygon and a
    raster with colours and partial coverage; plane 5 (tilted) with one triangle and no raster.
    The dense points are the covered cells' centres."""
    rng = np.random.default_rng(7)
    raw = _normal_that_renormalises(rng)
    n0 = raw / np.linalg.norm(raw)
    o0, a0 = plane_frame(n0, [0.3, 1.5, 2.0])
    floor = PlaneSegment(
        3,
        raw,  # stored as n0
        -float(n0 @ o0),
        o0,
        a0,
        (
            np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], float),
            np.array([[3.0, 0.2], [3.9, 0.2], [3.9, 1.1], [3.0, 1.1]]),
        ),
        [10, 11, 12, 13],
        [1, 2],
        0.012,
    )
    n1 = np.array([0.3, -0.2, -1.0])
    o1, a1 = plane_frame(n1, [1.0, 0.0, 4.0])
    n1 = n1 / np.linalg.norm(n1)
    wall = PlaneSegment(
        5, n1, -float(n1 @ o1), o1, a1, (np.array([[0, 0], [1, 0], [0.5, 0.8]]),), [14], [2], 0.02
    )
    h, w = 21, 40
    color = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    coverage = rng.integers(0, 4, (h, w)).astype(np.uint16)
    coverage[coverage > 0] += 300  # two bytes
    raster = PlaneRaster(3, 0.1, [-0.05, 0.0], color, coverage)
    covered = coverage > 0
    uv = raster.cell_centres()[covered]
    return DenseMap(
        segment=2,
        planes=(floor, wall),
        rasters=(raster,),
        points=floor.to_map(uv),
        colors=color[covered],
        point_plane=np.full(len(uv), 3),
        metres_per_unit=metres_per_unit,
    )


def write_dense_log(path: Path, dense: DenseMap) -> Path:
    frame = f"{topics.MAP_FRAME}{dense.segment}"
    with LogWriter(path) as w:
        w.write(topics.SLAM_PLANES, messages.planes_scene_update(dense, T_NS, frame), T_NS)
        w.write(topics.SLAM_DENSE_CLOUD, messages.dense_cloud_msg(dense, T_NS, frame), T_NS)
        w.write(topics.SLAM_PLANE_MAP, messages.plane_map_msg(dense, T_NS), T_NS)
    return path


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal bit for bit: dtype, shape and bytes."""
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def assert_same_dense(a: DenseMap, b: DenseMap) -> None:
    assert a.segment == b.segment and a.metres_per_unit == b.metres_per_unit
    assert len(a.planes) == len(b.planes) and len(a.rasters) == len(b.rasters)
    for p, q in zip(a.planes, b.planes, strict=True):
        assert p.id == q.id and p.offset == q.offset and p.rms == q.rms
        for name in ("normal", "origin", "axes", "point_ids", "keyframe_ids"):
            assert _same(getattr(p, name), getattr(q, name)), (p.id, name)
        assert len(p.polygons) == len(q.polygons)
        assert all(_same(u, v) for u, v in zip(p.polygons, q.polygons, strict=True))
    for r, s in zip(a.rasters, b.rasters, strict=True):
        assert r.plane_id == s.plane_id and r.cell == s.cell
        for name in ("uv0", "color", "coverage"):
            assert _same(getattr(r, name), getattr(s, name)), (r.plane_id, name)
    for name in ("points", "colors", "point_plane"):
        assert _same(getattr(a, name), getattr(b, name)), name


@pytest.mark.parametrize("scale", [0.25, None])
def test_plane_map_round_trip_is_exact(tmp_path: Path, scale: float | None) -> None:
    dense = dense_map(scale)
    path = write_dense_log(tmp_path / "dense.mcap", dense)
    with LogReader(path) as r:
        assert r.schema_of(topics.SLAM_PLANES) == "foxglove.SceneUpdate"
        assert r.schema_of(topics.SLAM_DENSE_CLOUD) == "foxglove.PointCloud"
        assert r.schema_of(topics.SLAM_PLANE_MAP) == "vsplam.PlaneMap"
        back = read_dense_map(r)
    assert back is not None
    assert_same_dense(dense, back)
    # and straight through the message, without a log
    msg = schemas.PlaneMap.FromString(messages.plane_map_msg(dense, T_NS).SerializeToString())
    assert msg.timestamp_ns == T_NS
    assert_same_dense(dense, messages.dense_map_from_msg(msg))


def test_empty_dense_map_round_trips() -> None:
    empty = DenseMap(segment=0, planes=())
    msg = schemas.PlaneMap.FromString(messages.plane_map_msg(empty, 0).SerializeToString())
    assert_same_dense(empty, messages.dense_map_from_msg(msg))
    assert len(messages.planes_scene_update(empty, 0).entities) == 0


def test_log_without_plane_map_reads_none(tmp_path: Path) -> None:
    with LogWriter(tmp_path / "x.mcap") as w:
        w.write(topics.SLAM_MAP, messages.point_cloud_msg(0, np.ones((3, 3)), None, "map0"), 0)
    with LogReader(tmp_path / "x.mcap") as r:
        assert read_dense_map(r) is None


def test_damaged_plane_map_is_a_clear_error(tmp_path: Path) -> None:
    msg = messages.plane_map_msg(dense_map(), T_NS)
    del msg.plane_normal[-1]
    with LogWriter(tmp_path / "bad.mcap") as w:
        w.write(topics.SLAM_PLANE_MAP, msg, T_NS)
    with LogReader(tmp_path / "bad.mcap") as r, pytest.raises(LogError) as err:
        read_dense_map(r)
    text = str(err.value)
    assert "bad.mcap" in text and "/slam/plane_map" in text and "plane_normal" in text
    assert "\n" not in text
    msg = messages.plane_map_msg(dense_map(), T_NS)
    msg.raster_coverage = msg.raster_coverage[:-2]
    with pytest.raises(ValueError, match="raster_coverage"):
        messages.dense_map_from_msg(msg)


def test_scene_update_one_textured_entity_per_plane(tmp_path: Path) -> None:
    dense = dense_map()
    path = write_dense_log(tmp_path / "dense.mcap", dense)
    with LogReader(path) as r:
        (m,) = list(r.messages([topics.SLAM_PLANES]))
    update = m.message
    assert [d.type for d in update.deletions] == [SceneEntityDeletion.ALL]
    assert [e.id for e in update.entities] == ["plane-3", "plane-5"]
    raster = dense.rasters[0]
    covered = raster.coverage > 0
    centres, cell_rgb = raster.cell_centres()[covered], raster.color[covered]
    for entity, plane in zip(update.entities, dense.planes, strict=True):
        assert entity.frame_id == "map2"
        assert len(entity.triangles) == len(plane.polygons)
        area = 0.0
        for prim in entity.triangles:
            xyz = np.array([[p.x, p.y, p.z] for p in prim.points])
            rgba = np.array([[c.r, c.g, c.b, c.a] for c in prim.colors])
            tris = np.array(prim.indices).reshape(-1, 3)
            assert len(rgba) == len(xyz) > 0 and len(tris) > 0 and tris.max() < len(xyz)
            assert np.abs(plane.distance(xyz)).max() < 1e-9  # on the plane
            rgb = np.round(rgba[:, :3] * 255)
            assert np.allclose(rgb, rgba[:, :3] * 255, atol=1e-9) and np.all(rgba[:, 3] == 1)
            uv = plane.to_plane(xyz)
            a, b, c = uv[tris[:, 0]], uv[tris[:, 1]], uv[tris[:, 2]]
            cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (
                c[:, 0] - a[:, 0]
            )
            assert np.all(cross > 0)  # counter-clockwise seen from the normal
            area += 0.5 * cross.sum()
            if plane.id == 5:  # no raster: the plain colour
                assert np.all(rgb == messages.PLANE_RGB)
                continue
            # the raster's colours: a vertex at a cell centre has its cell's colour, every
            # other vertex (the outline) one of the covered cells' colours
            d = np.linalg.norm(uv[:, None, :] - centres[None, :, :], axis=-1)
            at_centre = d.min(axis=1) < 1e-9
            assert at_centre.sum() > 10
            assert np.array_equal(rgb[at_centre], cell_rgb[d.argmin(axis=1)[at_centre]])
            palette = {tuple(c) for c in cell_rgb.tolist()}
            assert {tuple(c) for c in rgb.astype(int).tolist()} <= palette
        assert area == pytest.approx(plane.area, rel=1e-9)  # the polygons, covered exactly


def test_dense_cloud_decodes_to_the_points(tmp_path: Path) -> None:
    dense = dense_map()
    path = write_dense_log(tmp_path / "dense.mcap", dense)
    with LogReader(path) as r:
        (m,) = list(r.messages([topics.SLAM_DENSE_CLOUD]))
    cloud = m.message
    assert cloud.frame_id == "map2"
    kinds = {f.name: (f.offset, f.type) for f in cloud.fields}
    for c in "xyz":
        assert kinds[c][1] == PackedElementField.FLOAT32
    for c in ("red", "green", "blue", "alpha"):
        assert kinds[c][1] == PackedElementField.UINT8
    names = ["x", "y", "z", "red", "green", "blue", "alpha"]
    dtype = np.dtype(
        {
            "names": names,
            "formats": ["<f4"] * 3 + ["u1"] * 4,
            "offsets": [kinds[n][0] for n in names],
            "itemsize": cloud.point_stride,
        }
    )
    rec = np.frombuffer(cloud.data, dtype=dtype)
    assert len(rec) == len(dense.points)
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=-1)
    assert np.array_equal(xyz, dense.points.astype(np.float32))
    rgb = np.stack([rec["red"], rec["green"], rec["blue"]], axis=-1)
    assert np.array_equal(rgb, dense.colors) and np.all(rec["alpha"] == 255)


def _ply_counts(path: Path) -> dict[str, int]:
    """Element counts from a PLY header, parsed here (not by the exporter's reader)."""
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    text = head.decode("ascii")
    assert text.startswith("ply\nformat binary_little_endian 1.0\n")
    counts = {
        w[1]: int(w[2]) for w in (ln.split() for ln in text.splitlines()) if w[0] == "element"
    }
    # float x, y, z + uchar r, g, b: 15 bytes a vertex; uchar 3 + 3 int: 13 bytes a triangle
    assert len(body) == 15 * counts["vertex"] + 13 * counts.get("face", 0)
    return counts


def test_ply_export_writes_mesh_and_cloud(tmp_path: Path, capsys) -> None:
    dense = dense_map()
    log = write_dense_log(tmp_path / "dense.mcap", dense)
    out = tmp_path / "map.ply"
    written = export_log_files(log, "ply", out)
    cloud = tmp_path / "map.cloud.ply"
    assert written == (out, cloud)
    xyz, rgb, faces, _ = messages.dense_mesh(dense)
    assert _ply_counts(out) == {"vertex": len(xyz), "face": len(faces)}
    assert _ply_counts(cloud) == {"vertex": len(dense.points)}
    mxyz, mrgb, mfaces = exporters.read_ply_mesh(out)
    assert np.array_equal(mxyz, xyz.astype(np.float32).astype(np.float64))
    assert np.array_equal(mrgb, rgb) and np.array_equal(mfaces, faces)
    cxyz, crgb = exporters.read_ply(cloud)
    assert np.array_equal(cxyz, dense.points.astype(np.float32).astype(np.float64))
    assert np.array_equal(crgb, dense.colors)
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name or "partial" in p.name]
    # the command: both files, --overwrite, and the dense map chosen explicitly
    code = main(["export", str(log), "--format", "ply", "-o", str(out), "--map", "dense"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "output exists" in err
    code = main(["export", str(log), "--format", "ply", "-o", str(out), "--overwrite"])
    assert code == 0 and capsys.readouterr().out.split() == [str(out), str(cloud)]


def _export(capsys, log: Path, *argv: str) -> tuple[int, str]:
    code = main(["export", str(log), *argv])
    return code, capsys.readouterr().err


def test_ply_export_without_dense_map(tmp_path: Path, capsys) -> None:
    """A log without a dense map: ``auto`` writes the sparse map as today, ``dense`` is a
    one-line error; a log with only a dense map has no sparse map to give."""
    log = tmp_path / "sparse.mcap"
    pts = np.arange(12.0).reshape(4, 3)
    with LogWriter(log) as w:
        w.write(topics.SLAM_MAP, messages.point_cloud_msg(0, pts, None, "map0"), 0)
    assert export_log_files(log, "ply", tmp_path / "s.ply") == (tmp_path / "s.ply",)
    assert np.array_equal(exporters.read_ply(tmp_path / "s.ply")[0], pts)
    assert not (tmp_path / "s.cloud.ply").exists()
    d_ply = str(tmp_path / "d.ply")
    code, err = _export(capsys, log, "--format", "ply", "-o", d_ply, "--map", "dense")
    assert code == 2 and err.count("\n") == 1 and "no dense planar map" in err
    assert not (tmp_path / "d.ply").exists() and not (tmp_path / "d.cloud.ply").exists()
    dense_log = write_dense_log(tmp_path / "dense.mcap", dense_map())
    code, err = _export(capsys, dense_log, "--format", "ply", "-o", d_ply, "--map", "sparse")
    assert code == 2 and err.count("\n") == 1 and "no map points" in err
    t_txt = str(tmp_path / "t.txt")
    code, err = _export(capsys, dense_log, "--format", "tum", "-o", t_txt, "--map", "dense")
    assert code == 2 and err.count("\n") == 1 and "ply only" in err
