"""Durable per-session frame log: the raw frame messages, appended to MCAP before they are acked.

Each service run appends to a new segment (frames-NNNN.mcap) written without chunking and flushed
and fsync'ed per message, so a kill loses at most the message being written and the file up to it
stays readable. MCAP readers that need the summary section won't find one in a killed segment;
`read` streams records and stops at the first truncated one.
"""

from __future__ import annotations

import os
from pathlib import Path

TOPIC = "/aerotraj/frame_msg"


class SessionLog:
    def __init__(self, directory: Path):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._file = None
        self._writer = None
        self._channel = None

    def segments(self) -> list[Path]:
        return sorted(self.dir.glob("frames-*.mcap"))

    def read(self) -> dict[int, bytes]:
        """seq -> raw message bytes of every frame durably logged, over all segments."""
        import msgpack
        from mcap.records import Message
        from mcap.stream_reader import StreamReader

        frames: dict[int, bytes] = {}
        for seg in self.segments():
            with open(seg, "rb") as f:
                try:
                    for rec in StreamReader(f).records:
                        if isinstance(rec, Message):
                            frames[rec.sequence] = rec.data
                except Exception:  # a killed segment ends in a partial record
                    pass
        # Sanity: the sequence number inside must match the record's.
        return {s: d for s, d in frames.items() if msgpack.unpackb(d, raw=False).get("seq") == s}

    def append(self, seq: int, raw: bytes, t_ns: int) -> None:
        if self._writer is None:
            self._open_segment()
        self._writer.add_message(self._channel, log_time=t_ns, data=raw, publish_time=t_ns, sequence=seq)
        self._file.flush()
        os.fsync(self._file.fileno())

    def _open_segment(self) -> None:
        from mcap.writer import CompressionType, Writer

        n = len(self.segments())
        self._file = open(self.dir / f"frames-{n:04d}.mcap", "wb")
        self._writer = Writer(self._file, use_chunking=False, compression=CompressionType.NONE)
        self._writer.start(profile="aerotraj", library="aerotraj.cloud")
        self._channel = self._writer.register_channel(topic=TOPIC, message_encoding="msgpack", schema_id=0)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._file.close()
            self._writer = self._file = None
