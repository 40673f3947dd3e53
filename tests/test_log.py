"""The log format: schema round trips, atomic writes, compression per topic, ordering,
determinism, and agreement with the mcap library's own reader."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from conftest import write_demo_log
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import LogError, OutputExistsError
from vsplam.datasets.log import messages, schemas, topics
from vsplam.datasets.log.access import iter_images, read_camera, read_map_snapshot, read_trajectory
from vsplam.datasets.log.chunks import parse_chunk
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.log.writer import LogWriter, WriterConfig
from vsplam.datasets.mapdata import Keyframes, MapPoints, MapSnapshot, Observations


def _snapshot() -> MapSnapshot:
    rng = np.random.default_rng(0)
    cam = CameraModel(640, 480, 500, 501, 319.5, 239.5, "plumb_bob", (0.1, -0.01, 0.001, 0.0, 0.0))
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, 0, 3] = [0, 0.1, 0.2]
    kf = Keyframes(np.array([4, 7, 9]), np.array([0, 10, 20]), T, np.array([0, 0, 1]))
    pts = MapPoints(
        np.arange(5) + 100,
        rng.normal(size=(5, 3)),
        np.array([4, 4, 7, 9, 9]),
        np.array([0, 1, 2, 3, 0]),
        rng.uniform(0, 400, (5, 2)),
        rng.integers(0, 255, (5, 3)),
    )
    obs = Observations(
        np.array([100, 100, 101, 104]),
        np.array([4, 7, 4, 9]),
        rng.uniform(0, 400, (4, 2)),
        np.array([0, 1, 0, 2]),
    )
    return MapSnapshot(55, cam, kf, pts, obs).check()


def _messages() -> list[tuple[str, object]]:
    cam = CameraModel(640, 480, 500, 501, 319.5, 239.5)
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    return [
        (topics.CALIBRATION, messages.calibration_msg(cam, 1)),
        (topics.IMAGE, messages.compressed_image_msg(1, b"\xff\xd8jpegbytes", "jpeg")),
        (
            "/camera/raw",
            messages.raw_image_msg(1, np.arange(12, dtype=np.uint16).reshape(3, 4), "mono16"),
        ),
        (topics.GT_POSE, messages.pose_in_frame(1, T, topics.WORLD_FRAME)),
        (
            topics.SLAM_KEYFRAMES,
            messages.poses_in_frame(1, np.stack([T, np.eye(4)]), topics.MAP_FRAME),
        ),
        (
            topics.SLAM_MAP,
            messages.point_cloud_msg(1, np.ones((4, 3)), np.zeros((4, 3)), topics.MAP_FRAME),
        ),
        (
            topics.SLAM_TRACKING,
            schemas.TrackingStats(
                timestamp_ns=1, attempted=10, found=7, events=["keyframe"], quality="good"
            ),
        ),
        (
            topics.SLAM_FEATURE_TRACKS,
            schemas.FeatureTracks(
                timestamp_ns=1, point_ids=[1, 2], u=[1.5, 2.5], v=[3.0, 4.0], level=[0, 1]
            ),
        ),
        (topics.SLAM_MAP_SNAPSHOT, messages.map_snapshot_msg(_snapshot())),
        (
            topics.PLAN_PROFILE,
            schemas.PlanProfile(timestamp_ns=1, planner="flat", t=[0, 1], v=[0.1, 0.2]),
        ),
        (
            topics.SIM_WORLD_DESCRIPTION,
            schemas.WorldDescription(timestamp_ns=1, format="vsplam.world/1", yaml="a: 1\n"),
        ),
    ]


def test_every_schema_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "all.mcap"
    sent = _messages()
    with LogWriter(path) as w:
        for topic, msg in sent:
            w.write(topic, msg, 1)
    with LogReader(path) as r:
        got = {m.topic: m for m in r.messages()}
        assert set(got) == {t for t, _ in sent}
        for topic, msg in sent:
            assert got[topic].schema_name == msg.DESCRIPTOR.full_name
            # decoded with classes built from the file's schema: compare the wire form
            decoded = got[topic].message
            assert decoded.SerializeToString(deterministic=True) == msg.SerializeToString(
                deterministic=True
            ), topic
            assert type(decoded).DESCRIPTOR.full_name == msg.DESCRIPTOR.full_name
        assert read_map_snapshot(r).points.ids.tolist() == list(range(100, 105))
    # The mcap library's own reader agrees (the file is a standard MCAP).
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert sum(1 for _ in reader.iter_messages()) == len(sent)
        assert {s.name for s in reader.get_summary().schemas.values()} >= {
            "vsplam.MapSnapshot",
            "foxglove.RawImage",
        }


def _assert_same_map(a: MapSnapshot, b: MapSnapshot) -> None:
    """Equal time, camera and arrays (exactly)."""
    assert b.camera == a.camera and b.t_ns == a.t_ns
    for name in ("keyframes", "points", "observations"):
        x, y = getattr(a, name), getattr(b, name)
        for field in x.__dataclass_fields__:
            vx, vy = getattr(x, field), getattr(y, field)
            if isinstance(vx, np.ndarray):
                np.testing.assert_array_equal(vx, vy)
            else:
                assert vx == vy


def test_map_snapshot_round_trip_is_exact() -> None:
    snap = _snapshot()
    msg = messages.map_snapshot_msg(snap)
    # the camera is not in the snapshot (it is in the log's calibration): the field is empty,
    # so protobuf leaves it out of the wire form
    assert msg.camera_yaml == ""
    assert "camera_yaml" not in {f.name for f, _ in msg.ListFields()}
    assert messages.snapshot_msg_camera(msg) is None
    _assert_same_map(snap, messages.map_snapshot_from_msg(msg, snap.camera))


# One camera per distortion model CameraModel supports, with values that need every bit of
# a double.
ROUND_TRIP_CAMERAS = {
    "none": CameraModel(641, 479, 500.1234567890123, 501.98765432109876, 320.3333333333333, 239.1),
    "plumb_bob": CameraModel(
        752,
        480,
        458.654,
        457.296,
        367.215,
        248.375,
        "plumb_bob",
        (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 1.0 / 3.0),
    ),
    "plumb_bob_k1": CameraModel(640, 480, 525.0, 525.0, 319.5, 239.5, "plumb_bob", (0.1,)),
    "equidistant": CameraModel(
        848,
        800,
        286.1809997558594,
        286.3179931640625,
        421.6295166015625,
        399.4124755859375,
        "equidistant",
        (-0.011256, 0.049467001, -0.046559, 0.0092680002),
    ),
    "equidistant_zero": CameraModel(320, 240, 200.0, 200.0, 159.5, 119.5, "equidistant"),
}


def _bits(cam: CameraModel) -> bytes:
    """Every number of a camera, as bytes (tells 0.0 from -0.0; no rounding in ==)."""
    return np.array(
        [cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, *cam.coeffs], np.float64
    ).tobytes()


def test_every_distortion_model_has_a_round_trip_case() -> None:
    from vsplam.datasets.camera import DISTORTION_MODELS

    assert {c.distortion for c in ROUND_TRIP_CAMERAS.values()} == set(DISTORTION_MODELS)


@pytest.mark.parametrize("name", sorted(ROUND_TRIP_CAMERAS))
def test_camera_calibration_round_trip_is_exact(name: str, tmp_path: Path) -> None:
    """CameraModel -> foxglove.CameraCalibration (in a log file) -> CameraModel, float-exact,
    so a snapshot's camera needs no second serialisation."""
    cam = ROUND_TRIP_CAMERAS[name]
    assert messages.calibration_is_exact(cam)
    path = tmp_path / "cal.mcap"
    with LogWriter(path) as w:
        w.write(topics.CALIBRATION, messages.calibration_msg(cam, 5), 5)
    with LogReader(path) as r:
        back = read_camera(r)
    assert back == cam and back.distortion == cam.distortion
    assert _bits(back) == _bits(cam)


def test_plumb_bob_with_zero_coefficients_keeps_its_camera_in_the_snapshot(
    tmp_path: Path,
) -> None:
    """The one camera a CameraCalibration cannot hold exactly: plumb_bob with all-zero
    coefficients reads back as "none" (as a ROS CameraInfo does). Its snapshots keep the
    camera in camera_yaml, so they read back with exactly their camera."""
    cam = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5, "plumb_bob", (0.0,) * 5)
    back = messages.camera_from_calibration_msg(messages.calibration_msg(cam))
    assert back == cam.without_distortion() and back != cam
    assert not messages.calibration_is_exact(cam)
    s = _snapshot()
    snap = MapSnapshot(s.t_ns, cam, s.keyframes, s.points, s.observations)
    msg = messages.map_snapshot_msg(snap)
    assert msg.camera_yaml and messages.snapshot_msg_camera(msg) == cam
    path = tmp_path / "zero.mcap"
    with LogWriter(path) as w:
        w.write(topics.CALIBRATION, messages.calibration_msg(cam, 0), 0)
        w.write(topics.SLAM_MAP_SNAPSHOT, msg, snap.t_ns)
    with LogReader(path) as r:
        _assert_same_map(snap, read_map_snapshot(r))


def _run_like_log(path: Path, refined: CameraModel | None) -> tuple[MapSnapshot, MapSnapshot]:
    """A log written in the order of ``vsplam run``: the tracking calibration at 0, a
    snapshot per keyframe, the final snapshot at t_end and then, at the same log time, the
    refined calibration. Returns (a keyframe's snapshot, the final snapshot) as written."""
    from dataclasses import replace

    tracked = _snapshot()
    t_kf, t_end = 30, 80
    kf_snap = replace(tracked, t_ns=t_kf)
    final = replace(tracked, t_ns=t_end, camera=refined or tracked.camera)
    with LogWriter(path) as w:
        w.write(topics.CALIBRATION, messages.calibration_msg(tracked.camera, 0), 0)
        w.write(topics.SLAM_MAP_SNAPSHOT, messages.map_snapshot_msg(kf_snap), t_kf)
        w.write(topics.SLAM_MAP_SNAPSHOT, messages.map_snapshot_msg(final), t_end)
        if refined is not None:
            w.write(topics.SLAM_CALIBRATION, messages.calibration_msg(refined, t_end), t_end)
    return kf_snap, final


def test_final_snapshot_reads_in_the_refined_calibration(tmp_path: Path) -> None:
    from dataclasses import replace

    from vsplam.datasets.log.access import snapshot_camera

    tracked = _snapshot().camera
    refined = replace(tracked, fx=tracked.fx * 1.01, fy=tracked.fy * 0.99, cx=320.25)
    kf_snap, final = _run_like_log(tmp_path / "refined.mcap", refined)
    with LogReader(tmp_path / "refined.mcap") as r:
        got = read_map_snapshot(r)
        assert snapshot_camera(r, kf_snap.t_ns) == tracked  # before the refinement
        assert snapshot_camera(r, final.t_ns) == refined  # same log time: at or before
        assert snapshot_camera(r, final.t_ns - 1) == tracked
    _assert_same_map(final, got)
    assert got.camera == refined and _bits(got.camera) == _bits(refined)
    # without a refined calibration the snapshots are in the tracking calibration
    kf_snap, final = _run_like_log(tmp_path / "plain.mcap", None)
    with LogReader(tmp_path / "plain.mcap") as r:
        _assert_same_map(final, read_map_snapshot(r))
        assert snapshot_camera(r, kf_snap.t_ns) == tracked


def test_snapshots_that_carry_their_camera_still_read(tmp_path: Path) -> None:
    """Logs written while every snapshot carried camera_yaml: that camera wins (even over a
    calibration message that disagrees)."""
    import yaml

    snap = _snapshot()
    old = messages.map_snapshot_msg(snap)
    old.camera_yaml = yaml.safe_dump(snap.camera.to_dict(), sort_keys=True)
    other = CameraModel(640, 480, 400, 400, 320, 240)
    path = tmp_path / "old.mcap"
    with LogWriter(path) as w:
        w.write(topics.CALIBRATION, messages.calibration_msg(other, 0), 0)
        w.write(topics.SLAM_MAP_SNAPSHOT, old, snap.t_ns)
    with LogReader(path) as r:
        _assert_same_map(snap, read_map_snapshot(r))


def test_snapshot_without_any_calibration_is_an_error(tmp_path: Path) -> None:
    from vsplam.datasets.errors import CalibrationError

    path = tmp_path / "nocal.mcap"
    with LogWriter(path) as w:
        w.write(topics.SLAM_MAP_SNAPSHOT, messages.map_snapshot_msg(_snapshot()), 55)
    with LogReader(path) as r, pytest.raises(CalibrationError, match="no /camera/calibration"):
        read_map_snapshot(r)


def test_map_snapshot_check_catches_dangling_references() -> None:
    snap = _snapshot()
    bad = MapSnapshot(
        0,
        snap.camera,
        snap.keyframes,
        snap.points,
        Observations(np.array([999]), np.array([4]), np.zeros((1, 2)), np.zeros(1)),
    )
    with pytest.raises(ValueError, match="unknown map point"):
        bad.check()


def test_images_poses_and_calibration_read_back(demo_log) -> None:
    path, sent = demo_log
    with LogReader(path) as r:
        frames = list(iter_images(r))
        assert [f.data for f in frames] == sent["jpegs"]
        assert [f.t_ns for f in frames] == sent["times"].tolist()
        traj = read_trajectory(r, topics.GT_POSE)
        np.testing.assert_allclose(traj.T_world_cam, sent["poses"], atol=1e-12)
        assert read_camera(r) == sent["camera"]
        assert frames[3].decode().shape == (480, 640)


def test_topic_and_time_filters(demo_log) -> None:
    path, sent = demo_log
    t = sent["times"]
    with LogReader(path) as r:
        got = list(r.messages([topics.GT_POSE], start_ns=t[10], end_ns=t[20]))
        assert [m.log_time_ns for m in got] == t[10:20].tolist()
        allm = list(r.messages(decode=False))
        times = [m.log_time_ns for m in allm]
        assert times == sorted(times)
        assert len(allm) == 1 + 3 * len(t)


def test_compression_per_topic_class(demo_log) -> None:
    path, _ = demo_log
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    by_channel = {c.id: c.topic for c in summary.channels.values()}
    seen: dict[str, set[str]] = {}
    for ci in summary.chunk_indexes:
        for cid in ci.message_index_offsets:
            seen.setdefault(by_channel[cid], set()).add(ci.compression)
    assert seen[topics.IMAGE] == {""}
    assert seen[topics.GT_POSE] == {"zstd"} and seen[topics.SLAM_TRACKING] == {"zstd"}
    image_chunks = [ci for ci in summary.chunk_indexes if ci.compression == ""]
    assert len(image_chunks) > 1, "the test log should have several image chunks"


def test_same_input_same_bytes(tmp_path: Path) -> None:
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_demo_log(a, n=20)
    write_demo_log(b, n=20)
    assert hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()


def test_output_exists_is_refused(demo_log) -> None:
    path, _ = demo_log
    before = path.read_bytes()
    with pytest.raises(OutputExistsError, match="exists"):
        LogWriter(path)
    assert path.read_bytes() == before


def test_failed_writer_leaves_no_final_file_and_a_readable_partial(tmp_path: Path) -> None:
    path = tmp_path / "out.mcap"
    with pytest.raises(RuntimeError, match="boom"), LogWriter(path) as w:
        for i in range(5):
            w.write(topics.GT_POSE, messages.pose_in_frame(i, np.eye(4), "world"), i)
        raise RuntimeError("boom")
    assert not path.exists()
    (partial,) = tmp_path.glob("out.mcap.*.partial")
    assert partial == w.partial_path
    with LogReader(partial) as r:
        assert r.indexed and len(list(r.messages())) == 5


def test_killed_writer_leaves_a_salvageable_partial(tmp_path: Path) -> None:
    """Chunks flushed before a hard kill are readable from the .partial file."""
    path = tmp_path / "out.mcap"
    w = LogWriter(path)
    for i in range(300):
        w.write(topics.GT_POSE, messages.pose_in_frame(i * 10**8, np.eye(4), "world"), i * 10**8)
    w._file.flush()  # what the OS has when the process dies here (no close, no footer)
    with pytest.warns(UserWarning, match="recovered"):
        r = LogReader(w.partial_path)
    got = list(r.messages())
    assert 0 < len(got) < 300 and [m.log_time_ns for m in got] == [
        i * 10**8 for i in range(len(got))
    ]
    r.close()


def test_overlapping_chunks_merge_in_time_order(tmp_path: Path) -> None:
    """Image chunks and zstd chunks overlap in time; the reader merges them."""
    path = tmp_path / "o.mcap"
    write_demo_log(path, n=40)
    with LogReader(path) as r:
        msgs = list(r.messages(decode=False))
    keys = [(m.log_time_ns, m.topic) for m in msgs]
    assert [k[0] for k in keys] == sorted(k[0] for k in keys)


def test_chunk_parser_equals_mcap_breakup_chunk(demo_log) -> None:
    path, _ = demo_log
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    from io import BytesIO

    from mcap.data_stream import ReadDataStream

    for ci in summary.chunk_indexes:
        record = data[ci.chunk_start_offset : ci.chunk_start_offset + ci.chunk_length]
        chunk = Chunk.read(ReadDataStream(BytesIO(record[9:])))
        ref = [r for r in breakup_chunk(chunk, validate_crc=True)]
        ours = parse_chunk(record)
        assert len(ref) == len(ours)
        for a, b in zip(ref, ours, strict=True):
            if isinstance(a, Message):
                assert (a.channel_id, a.sequence, a.log_time, a.publish_time, a.data) == (
                    b.channel_id,
                    b.sequence,
                    b.log_time,
                    b.publish_time,
                    bytes(b.data),
                )
            else:
                assert a == b


def test_metadata_records(tmp_path: Path) -> None:
    path = tmp_path / "m.mcap"
    with LogWriter(path, metadata={topics.METADATA_CONFIG: {"yaml": "a: 1\n"}}) as w:
        w.write(topics.GT_POSE, PoseInFrame(), 0)
    with LogReader(path) as r:
        assert r.metadata[topics.METADATA_CONFIG] == {"yaml": "a: 1\n"}
        assert "version" in r.metadata[topics.METADATA_VSPLAM]


def test_not_an_mcap_file(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(b"hello world, not a log")
    with pytest.raises(LogError, match="not an MCAP file"):
        LogReader(path)
    with pytest.raises(LogError, match="not found"):
        LogReader(tmp_path / "missing.mcap")


def _rss_file_kb() -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("RssFile:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


@pytest.mark.skipif(_rss_file_kb() is None, reason="needs Linux's /proc/self/status RssFile")
def test_a_log_read_front_to_back_does_not_stay_resident(tmp_path: Path) -> None:
    """Chunks that have been read leave the process's resident pages (they stay in the page
    cache): reading a long log does not make the process as big as the log. Messages held
    past their chunk still read the same."""
    path = tmp_path / "big.mcap"
    rng = np.random.default_rng(0)
    payloads = [rng.integers(0, 256, 100_000, np.uint8).tobytes() for _ in range(300)]
    with LogWriter(path, config=WriterConfig(image_chunk_bytes=1_000_000)) as w:
        for i, p in enumerate(payloads):  # 30 MB of incompressible "images"
            w.write(topics.IMAGE, messages.compressed_image_msg(i, p, "jpeg"), i)
    before = _rss_file_kb()
    with LogReader(path) as r:
        held = [bytes(f.data) if i % 50 else f.data for i, f in enumerate(iter_images(r))]
        grown_mb = (_rss_file_kb() - before) / 1024
        assert [bytes(h) for h in held] == payloads
    assert grown_mb < 10, f"{grown_mb:.0f} MB of a 30 MB log stayed resident"
