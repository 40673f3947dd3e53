"""Salvage the readable part of a damaged log into a valid, indexed log."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

from vsplam.datasets.errors import InputError
from vsplam.datasets.fileio import check_output
from vsplam.datasets.log import topics
from vsplam.datasets.log.reader import Damage, LogDamageWarning, LogReader
from vsplam.datasets.log.writer import LogWriter


@dataclass(frozen=True)
class RecoverReport:
    """What :func:`recover_log` kept: ``messages`` copied to ``output``, ``damage`` skipped."""

    source: Path
    output: Path
    messages: int
    damage: tuple[Damage, ...]

    @property
    def complete(self) -> bool:
        """Whether the source had no damage (everything was kept)."""
        return not self.damage


def recover_log(src: str | Path, dst: str | Path, *, overwrite: bool = False) -> RecoverReport:
    """Copy every readable message of ``src`` (in log-time order) to a new log ``dst``.

    Corrupt chunks and damaged byte ranges are skipped (and reported), a truncated tail is
    dropped; schemas, channels and metadata that pass their CRCs are kept. ``src`` is only
    read (it may be a writer's ``.partial`` file; ``dst`` may not be ``src``). A source with
    nothing readable is an :class:`InputError` and writes nothing.
    """
    src, dst = Path(src), Path(dst)
    check_output(dst, overwrite, inputs=[src])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogDamageWarning)
        reader = LogReader(src, skip_corrupt=True)
    with reader:
        reader.verify()
        damage = reader.damage
        meta = {k: v for k, v in reader.metadata.items() if k != topics.METADATA_VSPLAM}
        meta["vsplam.recovered"] = {
            "source": str(src),
            "damage": "; ".join(str(d) for d in damage) or "none",
        }
        count = 0
        with LogWriter(dst, overwrite=overwrite, metadata=meta, inputs=[src]) as writer:
            registered: set[str] = set()
            for m in reader.messages(decode=False):
                if m.topic not in registered:
                    writer.register_channel(m.topic, *reader.channel_schema(m.topic))
                    registered.add(m.topic)
                writer.write_raw(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
                count += 1
            if count == 0:  # the writer leaves no file for a log without messages
                what = f"{damage[0]}" if damage else "the log holds no messages"
                more = f" and {len(damage) - 1} more damaged parts" if len(damage) > 1 else ""
                raise InputError(src, f"nothing to recover ({what}{more})")
    return RecoverReport(src, dst, count, tuple(damage))
