"""Plain-text formatting of library results for the CLI."""

from __future__ import annotations

from vsplam.datasets.log.info import LogInfo


def _secs(t_ns: int | None) -> str:
    return "-" if t_ns is None else f"{t_ns / 1e9:.3f}"


def format_info(info: LogInfo) -> str:
    size_mb = info.size_bytes / 1e6
    lines = [f"{info.path}  ({size_mb:.1f} MB, {'indexed' if info.indexed else 'NOT indexed'})"]
    width = max([len(t.topic) for t in info.topics] + [5])
    swidth = max([len(t.schema_name) for t in info.topics] + [6])
    lines.append(
        f"  {'topic':<{width}}  {'schema':<{swidth}}  {'count':>6}  {'start s':>10}  {'end s':>10}  rate"
    )
    for t in info.topics:
        rate = "-" if t.rate_hz is None else f"{t.rate_hz:.2f} Hz"
        lines.append(
            f"  {t.topic:<{width}}  {t.schema_name:<{swidth}}  {t.count:>6}  "
            f"{_secs(t.start_ns):>10}  {_secs(t.end_ns):>10}  {rate}"
        )
    if info.start_ns is not None and info.end_ns is not None:
        lines.append(f"time span: {(info.end_ns - info.start_ns) / 1e9:.3f} s")
    lines.append(
        f"frames: {info.frame_count}" + (f" on {info.image_topic}" if info.image_topic else "")
    )
    image = next((t for t in info.topics if t.topic == info.image_topic), None)
    if image and image.rate_hz:
        lines.append(f"frame rate: {image.rate_hz:.2f} Hz")
    if info.camera is not None:
        c = info.camera
        dist = c.distortion + (f" {list(c.coeffs)}" if c.is_distorted else "")
        lines.append(
            f"camera: {c.width}x{c.height} fx={c.fx:.3f} fy={c.fy:.3f} cx={c.cx:.3f} cy={c.cy:.3f} "
            f"distortion={dist}"
        )
    else:
        lines.append(f"camera: none ({info.camera_problem})")
    if info.ground_truth_topic:
        lines.append(
            f"ground truth: yes ({info.ground_truth_count} poses on {info.ground_truth_topic})"
        )
    else:
        lines.append("ground truth: no")
    for name, data in sorted(info.metadata.items()):
        items = ", ".join(f"{k}={v}" for k, v in sorted(data.items()) if len(v) < 200)
        lines.append(f"metadata {name}: {items}")
    if info.damage:
        for d in info.damage:
            lines.append(f"DAMAGE: {d}")
    else:
        lines.append("damage: none (all CRCs valid)")
    return "\n".join(lines)
