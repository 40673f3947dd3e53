"""What a log holds: topics, counts, time span, rates, calibration, ground truth, damage."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import VsplamError
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import CALIBRATION_SCHEMAS, IMAGE_SCHEMAS, POSE_SCHEMAS, read_camera
from vsplam.datasets.log.reader import Damage, LogDamageWarning, LogReader


@dataclass(frozen=True)
class TopicSummary:
    topic: str
    schema_name: str
    count: int
    start_ns: int | None
    end_ns: int | None

    @property
    def rate_hz(self) -> float | None:
        if self.count < 2 or self.start_ns is None or self.end_ns in (None, self.start_ns):
            return None
        return (self.count - 1) / ((self.end_ns - self.start_ns) * 1e-9)


@dataclass(frozen=True)
class LogInfo:
    path: Path
    size_bytes: int
    indexed: bool
    topics: tuple[TopicSummary, ...]
    camera: CameraModel | None
    camera_problem: str | None
    ground_truth_topic: str | None
    ground_truth_count: int
    image_topic: str | None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    damage: tuple[Damage, ...] = ()

    @property
    def start_ns(self) -> int | None:
        starts = [t.start_ns for t in self.topics if t.start_ns is not None]
        return min(starts) if starts else None

    @property
    def end_ns(self) -> int | None:
        ends = [t.end_ns for t in self.topics if t.end_ns is not None]
        return max(ends) if ends else None

    @property
    def frame_count(self) -> int:
        return next((t.count for t in self.topics if t.topic == self.image_topic), 0)


def log_info(path: str | Path) -> LogInfo:
    """Read a whole log once (checking every CRC) and summarise it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogDamageWarning)
        reader = LogReader(path, skip_corrupt=True)
    with reader:
        reader.verify()
        times: dict[str, list[int]] = {}
        for m in reader.messages(decode=False):
            times.setdefault(m.topic, []).append(m.log_time_ns)
        summaries = []
        for name, tinfo in reader.topics().items():
            t = np.array(times.get(name, []), dtype=np.int64)
            summaries.append(
                TopicSummary(
                    name,
                    tinfo.schema_name,
                    len(t),
                    int(t.min()) if len(t) else None,
                    int(t.max()) if len(t) else None,
                )
            )
        by_topic = {s.topic: s for s in summaries}
        camera, problem = None, None
        if reader.topics_with_schema(CALIBRATION_SCHEMAS):
            try:
                camera = read_camera(reader)
            except VsplamError as exc:
                problem = str(exc)
        else:
            problem = "no calibration"
        image_topics = reader.topics_with_schema(IMAGE_SCHEMAS)
        image = topics.IMAGE if topics.IMAGE in image_topics else (image_topics or [None])[0]
        gt = topics.GT_POSE if reader.schema_of(topics.GT_POSE) in POSE_SCHEMAS else None
        if gt is None:
            pose_topics = [
                t for t in reader.topics_with_schema(POSE_SCHEMAS) if not t.startswith("/slam")
            ]
            gt = pose_topics[0] if pose_topics else None
        return LogInfo(
            path=Path(path),
            size_bytes=reader.size,
            indexed=reader.indexed,
            topics=tuple(summaries),
            camera=camera,
            camera_problem=problem,
            ground_truth_topic=gt,
            ground_truth_count=by_topic[gt].count if gt else 0,
            image_topic=image,
            metadata=reader.metadata,
            damage=tuple(reader.damage),
        )
