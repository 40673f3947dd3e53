"""``vsplam sheet``: a PNG contact sheet of evenly spaced frames of a log."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vsplam.datasets.errors import InputError
from vsplam.datasets.fileio import atomic_path, check_output
from vsplam.datasets.log.access import image_topic, iter_images
from vsplam.datasets.log.reader import LogReader


def contact_sheet(
    log: str | Path,
    output: str | Path,
    count: int = 12,
    cols: int = 4,
    width: int = 320,
    overwrite: bool = False,
) -> Path:
    """Tile ``count`` evenly spaced frames (``width`` px wide each) with their times."""
    with LogReader(log) as reader:
        check_output(output, overwrite, inputs=[log])
        n = reader.topics()[image_topic(reader)].message_count
        if n == 0:
            raise InputError(log, "log has no images")
        wanted = set(np.linspace(0, n - 1, min(count, n)).round().astype(int).tolist())
        tiles = []
        for i, frame in enumerate(iter_images(reader)):
            if i in wanted:
                img = frame.decode(gray=False)
                img = cv2.resize(
                    img,
                    (width, round(img.shape[0] * width / img.shape[1])),
                    interpolation=cv2.INTER_AREA,
                )
                cv2.putText(
                    img,
                    f"{frame.t_ns / 1e9:.2f} s",
                    (6, 18),
                    cv2.FONT_HERSHEY_SIMPLEX,
                    0.5,
                    (0, 255, 255),
                    1,
                    cv2.LINE_AA,
                )
                tiles.append(img)
    rows = []
    for r in range(0, len(tiles), cols):
        row = tiles[r : r + cols]
        row += [np.zeros_like(tiles[0])] * (cols - len(row))
        rows.append(np.hstack(row))
    with atomic_path(output, overwrite, inputs=[log]) as tmp:
        _, buf = cv2.imencode(".png", np.vstack(rows))
        tmp.write_bytes(buf.tobytes())
    return Path(output)
