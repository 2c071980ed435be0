"""Rewrite an episode MCAP file whose writer was killed into a valid, indexed one.

A file cut by `kill -9` has no summary or footer, and may end inside a chunk; every record
before the cut is still readable in order. `recover(src, dst)` copies the header's
profile, every schema, channel, message and metadata record that was complete into a new
file written by mcap's Writer (chunked, zstd, with a summary, indexes and statistics), as
`dst.tmp` renamed to `dst`. What was lost (the partial last chunk, the result message and
the end-of-episode metadata) stays lost: `tail-sim inspect` on the new file says the
episode has no result. A file that is not MCAP (empty, other magic) or holds no complete
message raises RecoverError and leaves neither `dst` nor `dst.tmp`.
"""
from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import EndOfFile, McapError
from mcap.records import Attachment, Channel, DataEnd, Header, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import CompressionType, Writer

MAGIC = b"\x89MCAP0\r\n"  # the 8 bytes every MCAP file starts with (version 0)


class RecoverError(ValueError):
    """One-line reason nothing could be recovered."""


def not_mcap(path: str | Path) -> str | None:
    """Why `path` is not an MCAP file at all (empty, or other leading bytes), else None."""
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if not head:
        return "is empty (0 bytes), not an MCAP file"
    if head != MAGIC:
        return f"is not an MCAP file (it starts with {head[:8]!r}, not the MCAP magic)"
    return None


@dataclass
class Recovered:
    messages: int = 0
    channels: int = 0
    metadata: int = 0
    cut: str = ""                # why reading stopped early ("" if the file was complete)


class _Copier:
    def __init__(self, writer: Writer, out: Recovered):
        self.writer, self.out = writer, out
        self.schemas: dict[int, int] = {}     # source schema id -> new id
        self.channels: dict[int, int] = {}    # source channel id -> new id

    def take(self, record) -> None:
        w = self.writer
        if isinstance(record, Schema):
            self.schemas[record.id] = w.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            schema = self.schemas.get(record.schema_id, 0)
            self.channels[record.id] = w.register_channel(record.topic, record.message_encoding, schema,
                                                          dict(record.metadata))
            self.out.channels += 1
        elif isinstance(record, Message) and record.channel_id in self.channels:
            w.add_message(self.channels[record.channel_id], log_time=record.log_time, data=record.data,
                          publish_time=record.publish_time, sequence=record.sequence)
            self.out.messages += 1
        elif isinstance(record, Metadata):
            w.add_metadata(record.name, dict(record.metadata))
            self.out.metadata += 1
        elif isinstance(record, Attachment):
            w.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)


def recover(src: str | Path, dst: str | Path) -> Recovered:
    """Copy every complete record of `src` into a new valid MCAP file `dst`."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError("write the recovered file next to the original, not over it")
    out = Recovered()
    why = not_mcap(src)
    if why:
        raise RecoverError(f"{src} {why}: nothing to recover")
    tmp = dst.with_name(dst.name + ".tmp")
    try:
        _copy(src, tmp, out)
        if out.messages == 0:  # a "recovered" file with no step in it helps no one
            raise RecoverError(f"{src} holds no complete message ({src.stat().st_size} bytes; {out.cut or 'no data'}): "
                               "nothing to recover")
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, dst)
    return out


def _copy(src: Path, tmp: Path, out: Recovered) -> None:
    with open(src, "rb") as f, open(tmp, "wb") as g:
        records = StreamReader(f, validate_crcs=True).records
        try:
            first = next(records, None)
        except (McapError, ValueError, struct.error) as e:
            raise RecoverError(f"{src} has no readable MCAP header ({type(e).__name__}): nothing to recover") from None
        if not isinstance(first, Header):
            raise RecoverError(f"{src} does not start with an MCAP header: nothing to recover")
        writer = Writer(g, chunk_size=64 * 1024 * 1024, compression=CompressionType.ZSTD, enable_data_crcs=True)
        writer.start(profile=first.profile, library=f"{first.library} (recovered by tail-sim)")
        copier = _Copier(writer, out)
        try:
            for record in records:
                if isinstance(record, DataEnd):
                    break    # the summary that follows repeats schemas and channels
                copier.take(record)
        except EndOfFile:
            out.cut = "the file ends without a summary or footer"
        except CRCValidationError as e:
            out.cut = f"a chunk fails its CRC ({e})"
        except (McapError, ValueError, struct.error) as e:
            out.cut = f"unreadable record ({e})"
        writer.finish()
        g.flush()
        os.fsync(g.fileno())
