"""Writing settings for, and reading of, the swarm's MCAP logs, including ones cut short by SIGKILL.

A log is what ``swarm record`` writes: one channel per zenoh key (topic = the key), JSON messages
with a JSON Schema, zstd-compressed chunks. A recorder killed with SIGKILL leaves a file without
its summary and footer, and usually with a half-written last chunk; the ordinary (seeking) reader
fails on it. Here the file is read front to back with mcap's ``StreamReader`` (what
``NonSeekingReader(...).iter_messages(log_time_order=False)`` runs on; used directly because it
also hands over the metadata records in the same single pass), chunk CRCs checked, and the first
truncated record ends the read: every message of every complete chunk is yielded, nothing of the
partial one. :func:`recover` rewrites that into a valid file. The readers here return the JSON
channels (the raw keys, ``/scene/metrics``); the scene's protobuf channels are left to Foxglove and
``deploy/recording/scene_plot.py``.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import IO, Any

from mcap.exceptions import EndOfFile
from mcap.records import Channel, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

# A chunk is closed when it holds this many uncompressed bytes; the recorder also closes one at
# least every FLUSH_EVERY_S, so a SIGKILL loses at most about that much time of data.
CHUNK_SIZE = 256 * 1024
COMPRESSION = CompressionType.ZSTD
FLUSH_EVERY_S = 0.5

# What reading a record cut off part-way raises (measured by truncating a log at every offset): a
# short read, either at a field (struct.error) or at the end of a record (EndOfFile). Anything else,
# such as a chunk CRC mismatch or a bad magic, is corruption and propagates.
_TRUNCATED = (EndOfFile, struct.error)


def new_writer(stream: IO[bytes], library: str) -> Writer:
    """A started MCAP writer with the log's chunking and compression."""
    writer = Writer(stream, chunk_size=CHUNK_SIZE, compression=COMPRESSION)
    writer.start(profile="", library=library)
    return writer


class _Scan:
    """The readable records of a log in file order; ``complete`` is set once the footer is read."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = path
        self.complete = False

    def __iter__(self) -> Iterator[McapRecord]:
        with open(self.path, "rb") as f:
            try:
                yield from StreamReader(f, validate_crcs=True).records
            except _TRUNCATED:
                return
            self.complete = True  # the reader stops only after the footer and the closing magic


def read_messages(path: str | os.PathLike[str],
                  facts: dict[str, Any] | None = None) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield ``(topic, log_time_ns, message)`` of the JSON channels in file order, from a complete or a
    truncated log. ``facts``, if given, gets ``complete`` (the file has its footer), ``topics`` (how many
    JSON channels) and ``metadata`` (its metadata records by name) once the iteration is done."""
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    scan = _Scan(path)
    for rec in scan:
        if isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message) and channels[rec.channel_id].message_encoding == "json":
            yield channels[rec.channel_id].topic, rec.log_time, json.loads(rec.data)
        elif isinstance(rec, Metadata):
            metadata[rec.name] = dict(rec.metadata)
    if facts is not None:
        facts["complete"] = scan.complete
        facts["topics"] = len({c.topic for c in channels.values() if c.message_encoding == "json"})
        facts["metadata"] = metadata


@dataclass
class Log:
    """A log in memory, grouped by topic; ``log_times[topic][i]`` goes with ``messages[topic][i]``."""

    messages: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    log_times: dict[str, list[int]] = field(default_factory=dict)  # receive wall time, ns
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)  # by record name
    complete: bool = False  # False: the file was cut short (the recorder was killed)


def load_log(path: str | os.PathLike[str]) -> Log:
    """Load every readable JSON message and metadata record of a log."""
    log, facts = Log(), {}
    for topic, log_time, m in read_messages(path, facts):
        log.messages.setdefault(topic, []).append(m)
        log.log_times.setdefault(topic, []).append(log_time)
    log.metadata, log.complete = facts["metadata"], facts["complete"]
    return log


def recover(path_in: str | os.PathLike[str], path_out: str | os.PathLike[str]) -> int:
    """Rewrite what is readable of ``path_in`` into a valid log at ``path_out``; returns the message count."""
    if os.path.abspath(path_in) == os.path.abspath(path_out):
        raise ValueError(f"recover: output {path_out} would overwrite its input")
    schema_ids: dict[int, int] = {0: 0}  # input id -> output id (0 = no schema)
    channel_ids: dict[int, int] = {}
    count = 0
    with open(path_out, "wb") as out:
        writer = new_writer(out, library="swarmshape recover")
        for rec in _Scan(path_in):
            # a complete file repeats schemas and channels in its summary: keep the first of each
            if isinstance(rec, Schema) and rec.id not in schema_ids:
                schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channel_ids:
                channel_ids[rec.id] = writer.register_channel(
                    rec.topic, rec.message_encoding, schema_ids[rec.schema_id], dict(rec.metadata))
            elif isinstance(rec, Message):
                writer.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time,
                                   rec.sequence)
                count += 1
            elif isinstance(rec, Metadata):
                writer.add_metadata(rec.name, dict(rec.metadata))
        writer.finish()
    return count
