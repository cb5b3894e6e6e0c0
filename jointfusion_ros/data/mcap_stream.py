"""Unfinished MCAP files: a recording that stopped without its summary and footer (the recorder
was killed, the robot lost power, the disk filled up), read front to back.

The mcap library's seeking reader (and rosbags, which uses the same layout) starts from the
footer at the end of the file, so such a file does not open at all. Its data section still holds
every chunk written before the cut, each with its schemas, channels and messages; the stream
reader walks them in file order and stops with `EndOfFile` at the cut. Here that walk yields the
messages of every complete chunk in log-time order (chunks are written in time order, their
messages sorted within a chunk window by a heap, as `bags._read_mcap_skipping` does), skips and
counts a chunk that fails its checksum or does not decompress, and records the cut itself as one
damage entry: the last, incomplete chunk is what is lost.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Protocol

MCAP_MAGIC = b"\x89MCAP0\r\n"


class Damage(Protocol):
    """What a read skipped (`bags.BagDamage`)."""

    def add(self, text: str) -> None: ...


def is_unfinished(path: Path) -> bool:
    """Whether an MCAP file lacks its closing magic (so its footer and summary are missing)."""
    try:
        with path.open("rb") as f:
            head = f.read(len(MCAP_MAGIC))
            f.seek(0, 2)
            size = f.tell()
            if head != MCAP_MAGIC or size < 2 * len(MCAP_MAGIC):
                return head == MCAP_MAGIC
            f.seek(size - len(MCAP_MAGIC))
            return f.read() != MCAP_MAGIC
    except OSError:
        return False


def in_log_time_order(chunks: Iterable[tuple[int, list]]) -> Iterator:
    """The messages (`bags.BagMessage`) of chunks given as (first log time, messages), in order
    of their first log time, yielded in log-time order (file order where equal): a chunk's
    messages may come after the next chunk's first, so each waits in a heap until no later chunk
    can hold an earlier one."""
    heap: list[tuple[int, int, object]] = []
    seq = 0
    for start, messages in chunks:
        while heap and heap[0][0] < start:
            yield heapq.heappop(heap)[2]
        for m in messages:
            seq += 1
            heapq.heappush(heap, (m.log_time_ns, seq, m))
    while heap:
        yield heapq.heappop(heap)[2]


def read_unfinished(path: Path, topics: set[str] | None, damage: Damage) -> Iterator:
    """The messages of an unfinished MCAP file (see the module docstring), as `bags.BagMessage`.

    Args:
        path: the .mcap file.
        topics: only these topics (None: all).
        damage: gets one entry per skipped chunk and one for the cut.
    """
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    from jointfusion_ros.data.bags import BagMessage

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, int]] = {}  # id -> (topic, schema id)

    def take(records: list) -> list:  # noqa: ANN001
        """The messages of `records` on the wanted topics; their schemas and channels noted."""
        out = []
        for r in records:
            if isinstance(r, Schema):
                schemas[r.id] = r.name
            elif isinstance(r, Channel):
                channels[r.id] = (r.topic, r.schema_id)
            elif isinstance(r, Message) and r.channel_id in channels:
                topic, schema = channels[r.channel_id]
                if (topics is None or topic in topics) and schema in schemas:
                    out.append(BagMessage(topic, schemas[schema], int(r.log_time), bytes(r.data)))
        return out

    def chunks() -> Iterator[tuple[int, list]]:
        with path.open("rb") as f:
            records = StreamReader(f, emit_chunks=True).records
            offset = 0
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    damage.add(f"{path.name} ends after byte {f.tell()} without its summary (an unfinished "
                               "recording): read to there")
                    return
                except EndOfFile:
                    damage.add(f"{path.name} is cut at byte {f.tell()} inside a record (an unfinished recording): "
                               f"the chunks before byte {offset} were read")
                    return
                except Exception as exc:  # a record that does not parse: nothing after it can be framed
                    damage.add(f"{path.name}: unreadable record after byte {offset} ({exc.__class__.__name__}): "
                               "read to there")
                    return
                offset = f.tell()
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as exc:  # CRC mismatch; zstd and lz4 raise their own types
                        damage.add(f"{path.name}: chunk before byte {offset}, log time "
                                   f"{record.message_start_time * 1e-9:.3f}-{record.message_end_time * 1e-9:.3f} "
                                   f"s: {exc}")
                        continue
                    yield record.message_start_time, take(inner)
                else:  # schemas, channels and messages outside chunks (an unchunked file): held to the end
                    yield -1, take([record])

    yield from in_log_time_order(chunks())


_SCANS: dict[tuple[str, int, int], dict[str, tuple[str, int]]] = {}


def scan_unfinished(path: Path) -> dict[str, tuple[str, int]]:
    """topic -> (message type, message count) of an unfinished MCAP file's readable part (kept per
    file, size and modification time: topic detection and the progress count both ask)."""
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _SCANS:

        class _Ignore:
            def add(self, text: str) -> None:
                pass

        out: dict[str, tuple[str, int]] = {}
        for m in read_unfinished(path, None, _Ignore()):
            msgtype, n = out.get(m.topic, (m.msgtype, 0))
            out[m.topic] = (msgtype, n + 1)
        _SCANS.clear()  # one bag at a time
        _SCANS[key] = out
    return _SCANS[key]


def messages_by_topic(files: list[Path]) -> dict[str, tuple[str, int]] | None:
    """`scan_unfinished` over a bag's files when any of them is unfinished, else None."""
    if not files or not any(is_unfinished(f) for f in files):
        return None
    out: dict[str, tuple[str, int]] = {}
    for file in files:
        for topic, (msgtype, n) in scan_unfinished(file).items():
            out[topic] = (msgtype, out.get(topic, (msgtype, 0))[1] + n)
    return out
