"""Recovery of a bag whose writer was killed, as ``ros2 bag reindex`` does.

A recorder killed outright (SIGKILL, a crash) leaves its storage file without
``metadata.yaml`` (and an MCAP file without its summary section). :func:`salvage` reads
what was flushed without them; :func:`reindex` (``affordance bag-reindex``) rebuilds the
bag from it.
"""

from __future__ import annotations

import os
import sqlite3
import struct
from collections.abc import Iterator
from contextlib import closing
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

from rosbags.interfaces import Connection, ConnectionExtRosbag2
from rosbags.rosbag2 import (
    Reader,
)
from rosbags.rosbag2.storage_mcap import (
    Schema,
    decompress,
    get_msgdef,
    get_qos,
    read_bytes,
    read_sized,
    read_string,
)

from ..errors import some
from .storage import (
    BAG_FAILURES,
    SUFFIXES,
    BagError,
    BagWriter,
    foreign_entries,
    messages,
    storage_files,
    zstd,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"
#: How a zstd frame begins; CDR data begins with its encapsulation kind, 00 00 to 00 03.
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


def salvage(path: Path) -> tuple[list[Connection], Iterator[tuple[Connection, int, bytes]]]:
    """The connections and the messages (connection, receive time ns, raw CDR) a storage file
    holds, read without the index and metadata its writer adds on close: every whole MCAP
    chunk up to where the file is cut or damaged, every committed sqlite3 transaction (an
    interrupted one is rolled back first). The MCAP list fills as the messages are read."""
    if path.suffix == ".db3":
        return _salvage_sqlite3(path)
    connections: list[Connection] = []
    return connections, _salvage_mcap(path, connections)


def _salvage_sqlite3(path: Path
                     ) -> tuple[list[Connection], Iterator[tuple[Connection, int, bytes]]]:
    try:  # a plain open rolls back the transaction a killed writer left in its journal
        with closing(sqlite3.connect(path)) as db:
            db.execute("SELECT count(*) FROM messages").fetchone()
        reader = Reader(path)
        reader.open()
    except BAG_FAILURES as exc:
        raise BagError(f"{path}: not a readable sqlite3 bag file ({exc})") from exc

    def read() -> Iterator[tuple[Connection, int, bytes]]:
        try:  # without metadata.yaml, compressed messages are known by their zstd frames
            for conn, log_time, raw in messages(reader, path):
                yield conn, log_time, zstd.decompress(raw) if raw[:4] == ZSTD_MAGIC else raw
        finally:
            reader.close()

    return list(reader.connections), read()


def _mcap_records(bio: BinaryIO, end: int) -> Iterator[tuple[int, bytes]]:
    """(opcode, content) of each whole MCAP record from here to ``end``; stops at a cut one."""
    while bio.tell() + 9 <= end:
        opcode, size = struct.unpack("<BQ", bio.read(9))
        if bio.tell() + size > end:
            return
        yield opcode, bio.read(size)


def _salvage_mcap(path: Path, connections: list[Connection]
                  ) -> Iterator[tuple[Connection, int, bytes]]:
    """The messages of :func:`salvage` for an MCAP file (as rosbags and rosbag2 write it:
    schemas, channels and messages in chunks, then the summary section, which is skipped)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Connection] = {}

    def parse(opcode: int, body: bytes) -> Iterator[tuple[Connection, int, bytes]]:
        rec = BytesIO(body)
        if opcode == 0x06:  # chunk
            size, crc = struct.unpack("<16xQI", rec.read(28))
            compression = read_string(rec)
            data = decompress(read_sized(rec), compression, size, crc)
            for inner in _mcap_records(BytesIO(data), len(data)):
                yield from parse(*inner)
        elif opcode == 0x03:  # schema
            (key,) = struct.unpack("<H", rec.read(2))
            schemas[key] = Schema(key, read_string(rec), read_string(rec), read_string(rec))
        elif opcode == 0x04:  # channel
            key, schema_id = struct.unpack("<HH", rec.read(4))
            schema = schemas[schema_id]
            topic, encoding = read_string(rec), read_string(rec)
            channels[key] = Connection(key, topic, schema.name, get_msgdef(schema), "", 0,
                                       ConnectionExtRosbag2(encoding, get_qos(read_bytes(rec))),
                                       None)
            connections.append(channels[key])
        elif opcode == 0x05:  # message: channel, sequence, log time, publish time, data
            key, _, log_time, _ = struct.unpack("<HIQQ", rec.read(22))
            yield channels[key], log_time, rec.read()

    try:
        bio = path.open("rb")
    except OSError as exc:
        raise BagError(f"{path}: cannot read ({exc})") from exc
    with bio:
        if bio.read(8) != MCAP_MAGIC:
            raise BagError(f"{path}: not an MCAP file")
        for opcode, body in _mcap_records(bio, os.fstat(bio.fileno()).st_size):
            if opcode in (0x0F, 0x02):  # data end, footer: the summary section follows
                return
            try:  # a record that does not parse is damage: what follows is not trusted
                found = list(parse(opcode, body))
            except BAG_FAILURES:
                return
            yield from found


def reindex(path: str | Path) -> dict[str, int]:
    """Rebuild the bag directory ``path`` from its storage file, as ``ros2 bag reindex``
    does, for a recording whose writer was killed (no metadata.yaml; an MCAP file without
    its summary) or a bag whose metadata.yaml was lost: what :func:`salvage` reads goes into
    a new bag of the same storage, uncompressed, which replaces the old one once finished
    (interrupted, it is dropped and the old one stays as it was). Returns the message count
    per topic."""
    path = Path(path)
    if not path.is_dir():
        raise BagError(f"{path}: no such bag directory")
    if foreign := foreign_entries(path):
        raise BagError(f"{path}: not a bag directory (it holds {some(foreign, 3)}); only a "
                       f"bag is rebuilt")
    files = storage_files(path)
    if len(files) != 1:
        raise BagError(f"{path}: expected one .mcap or .db3 file, found "
                       f"{', '.join(f.name for f in files) or 'none'}")
    connections, stream = salvage(files[0])
    with BagWriter(path, SUFFIXES[files[0].suffix], overwrite=True,
                   finish_on_interrupt=False) as writer:
        for conn, log_time, raw in stream:
            writer.write(writer.connection(conn.topic, conn.msgtype, conn), log_time, raw)
        for conn in connections:  # topics that had no message yet
            writer.connection(conn.topic, conn.msgtype, conn)
    return writer.counts
