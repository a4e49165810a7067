"""Rosbag2 bags on disk: reading and writing with the pure-Python ``rosbags`` library.

Both storage formats (sqlite3 ``.db3`` and ``.mcap``) with the ROS 2 Jazzy typestore and no
DDS. Every failure of a damaged or missing bag is a one-line :class:`BagError`. A
:class:`BagWriter` never leaves a half-written bag unnoticed: it writes beside the target
and renames the finished bag into place, or (``incremental``, for recording) grows it in
place with periodic flushes that :func:`affordance_ros.rosbag.reindex.reindex` can recover.
"""

from __future__ import annotations

import os
import re
import shutil
import sqlite3
import struct
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import apsw
from rosbags.interfaces import Connection
from rosbags.rosbag2 import (
    CompressionFormat,
    CompressionMode,
    Reader,
    ReaderError,
    StoragePlugin,
    Writer,
    WriterError,
)
from rosbags.rosbag2.storage_mcap import (
    McapWriter,
)
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

try:  # the zstd rosbags decompresses with: stdlib from Python 3.14, else the backport
    from compression import zstd
except ImportError:
    from backports import zstd

from ..errors import AffordanceError, some

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
STORAGES: dict[str, StoragePlugin] = {"mcap": StoragePlugin.MCAP,
                                      "sqlite3": StoragePlugin.SQLITE3}
#: The storage file suffix of each storage.
SUFFIXES: dict[str, str] = {".mcap": "mcap", ".db3": "sqlite3"}
#: The names in a rosbag2 bag directory.
_BAG_ENTRY = re.compile(r"metadata\.yaml|.+\.(mcap|db3|db3-journal|db3-wal|db3-shm|zstd)")
IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
#: What rosbags raises on damaged files (its sqlite3 storage reads through apsw; a record
#: length that damage made huge overflows or fails to allocate; lz4 raises RuntimeErrors).
BAG_FAILURES = (ReaderError, WriterError, zstd.ZstdError, apsw.Error, sqlite3.Error, OSError,
                 struct.error, EOFError, KeyError, IndexError, ValueError, AssertionError,
                 ArithmeticError, MemoryError, RuntimeError)



class BagError(AffordanceError, RuntimeError):
    """A bag that cannot be read or written, or lacks what was asked for; one line."""



# -- reading -----------------------------------------------------------------------------------
@contextmanager
def open_bag(path: str | Path) -> Iterator[Reader]:
    """An open rosbags Reader (a bag directory, or a bare .mcap / .db3 file)."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    if path.is_dir() and not (path / "metadata.yaml").exists() and storage_files(path):
        raise BagError(f"{path}: an unfinished bag, {storage_files(path)[0].name} without "
                       f"metadata.yaml (a killed recorder leaves one); run affordance "
                       f"bag-reindex {path} to rebuild it")
    for storage_file in [path] if path.is_file() else storage_files(path):
        if storage_file.suffix == ".db3" and (short := sqlite_shortfall(storage_file)):
            raise BagError(f"{path}: corrupt or truncated bag ({storage_file.name}: {short})")
    try:
        reader = Reader(path)
        reader.open()
    except (FileNotFoundError, *BAG_FAILURES) as exc:
        raise BagError(f"{path}: not a readable rosbag2 bag ({exc})") from exc
    try:
        yield reader
    finally:
        with suppress(Exception):
            reader.close()


def sqlite_shortfall(db: Path) -> str | None:
    """Why a .db3 file is shorter than its header says (page size x page count), or None:
    a truncated copy, whose missing pages SQLite reads as zeros with its integrity check
    passing, so damaged messages would come back as data. None too while a -wal file
    holds pages the file does not have yet, or where the header's count is not current."""
    try:
        with db.open("rb") as handle:
            header = handle.read(100)
            size = os.fstat(handle.fileno()).st_size
    except OSError as exc:
        return f"cannot read ({exc})"
    if len(header) < 100 or not header.startswith(b"SQLite format 3\0") or \
            db.with_name(db.name + "-wal").exists():
        return None   # not SQLite (the reader says so), or pages still in the write-ahead log
    page_size = int.from_bytes(header[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    pages, changes, valid_for = (int.from_bytes(header[k:k + 4], "big") for k in (28, 24, 92))
    if pages and changes == valid_for and size < pages * page_size:
        return f"{size} bytes, its header says {pages} pages of {page_size}"
    return None


def topic_types(reader: Reader) -> dict[str, str]:
    """Topic -> message type of an open bag, sorted by topic."""
    return {topic: info.msgtype or "?" for topic, info in sorted(reader.topics.items())}


def messages(reader: Reader, path: str | Path, connections: list[Connection] | None = None
             ) -> Iterator[tuple[Connection, int, bytes]]:
    """(connection, receive time ns, raw CDR) in time order; a damaged file is a BagError."""
    stream = reader.messages(connections or reader.connections)
    while True:
        try:
            item = next(stream)
        except StopIteration:
            return
        except BAG_FAILURES as exc:
            raise BagError(f"{path}: corrupt or truncated bag ({type(exc).__name__}: {exc})"
                           ) from exc
        yield item


def deserialize(raw: bytes | memoryview, msgtype: str, topic: str) -> Any:
    """A rosbags message from CDR bytes; unknown types and damaged data are BagErrors."""
    if msgtype not in TYPESTORE.types:
        raise BagError(f"topic {topic}: message type {msgtype} is unknown to the ROS 2 Jazzy "
                       f"typestore")
    try:
        return TYPESTORE.deserialize_cdr(raw, msgtype)
    except Exception as exc:  # rosbags raises assorted errors on short or garbled CDR
        raise BagError(f"topic {topic}: a {msgtype} message could not be decoded "
                       f"({type(exc).__name__}: {exc})") from exc


# -- writing -----------------------------------------------------------------------------------
def storage_files(path: Path) -> list[Path]:
    """The .mcap and .db3 files of a bag directory, sorted; none for anything else."""
    if not path.is_dir():
        return []
    return sorted(p for p in path.iterdir() if p.suffix in SUFFIXES and p.is_file())


def foreign_entries(path: Path) -> list[str]:
    """What in the directory ``path`` is no part of a rosbag2 bag (metadata.yaml, storage
    files, sqlite3 journals, zstd-compressed files); all of it for anything but a directory
    with a bag in it. A bag is replaced or rebuilt only when this is empty."""
    if path.is_symlink() or not path.is_dir():
        return [path.name]
    names = sorted(p.name for p in path.iterdir())
    if "metadata.yaml" not in names and not storage_files(path):
        return names or ["(empty)"]
    return [n for n in names if not _BAG_ENTRY.fullmatch(n)]


def check_output(path: Path, overwrite: bool = False, hint: str = "") -> None:
    """Refuse an output bag path that exists, unless ``overwrite`` and it is a bag (see
    :func:`foreign_entries`): nothing else is ever replaced. ``hint`` ends the refusal (how
    to allow it)."""
    if not os.path.lexists(path):
        return
    if not overwrite:
        raise BagError(f"{path} exists already; remove it or choose another output{hint}")
    if foreign := foreign_entries(path):
        raise BagError(f"{path} exists and is not a rosbag2 bag directory (it holds "
                       f"{some(foreign, 3)}); only a bag is overwritten")


def _rihs01(msgdef: str, msgtype: str, topic: str) -> str:
    """The RIHS01 hash of a ``.msg`` definition (its dependencies after it, as rosbag2 stores
    them), for a type the typestore lacks: an MCAP file keeps the definition but not the
    hash, which only metadata.yaml held, so a bag rebuilt without one needs it computed."""
    store = get_typestore(Stores.ROS2_JAZZY)   # a fresh copy: its standard types resolve
    try:
        store.register(get_types_from_msg(msgdef, msgtype))
        return store.hash_rihs01(msgtype)
    except Exception as exc:   # rosbags' parser raises its own and plain errors alike
        raise BagError(f"topic {topic}: the definition of {msgtype} in the bag does not "
                       f"parse ({exc})") from None


class BagWriter:
    """A rosbag2 writer that never leaves a half-written bag unnoticed.

    By default it writes into ``.<name>.partial-*/<name>`` beside the target (so the storage
    file inside carries the final name) and renames it into place on close, over the old bag
    with ``overwrite``, which is kept until then. Leaving the ``with`` block normally or by
    KeyboardInterrupt finishes the bag (a replay stopped with Ctrl-C keeps what it wrote);
    any other exception removes it, and so does KeyboardInterrupt with
    ``finish_on_interrupt`` False (a rebuild, whose partial copy must never replace the
    bag it is rebuilding).

    ``incremental`` (for recording) writes at ``path`` itself, :meth:`flush` hands what was
    written to the storage file, and an exception after the first message finishes the bag
    too: a process killed outright leaves what it flushed, for :func:`.reindex.reindex`.
    """

    def __init__(self, path: str | Path, storage: str = "mcap", compress: bool = False, *,
                 overwrite: bool = False, incremental: bool = False,
                 finish_on_interrupt: bool = True) -> None:
        self.path = Path(path)
        self.finish_on_interrupt = finish_on_interrupt
        self.compress = compress
        if storage not in STORAGES:
            raise BagError(f"storage {storage!r}: expected one of {', '.join(STORAGES)}")
        check_output(self.path, overwrite and not incremental)
        self.storage = storage
        self.overwrite = overwrite
        self.incremental = incremental
        self._tmp: Path | None = None
        self._writer: Writer | None = None
        self._connections: dict[tuple[str, str], Connection] = {}
        self._unflushed = 0
        self.counts: dict[str, int] = {}

    def __enter__(self) -> BagWriter:
        return self.open()

    def open(self) -> BagWriter:
        """Create the bag (in the thread that will write it: sqlite3 needs that)."""
        parent = self.path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            target = self.path
            if not self.incremental:
                self._tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-",
                                                  dir=parent))
                target = self._tmp / self.path.name
            self._writer = Writer(target, version=Writer.VERSION_LATEST,
                                  storage_plugin=STORAGES[self.storage])
            if self.compress:  # zstd chunks in mcap, zstd messages in sqlite3
                self._writer.set_compression(
                    CompressionMode.STORAGE if self.storage == "mcap" else CompressionMode.MESSAGE,
                    CompressionFormat.ZSTD)
            self._writer.open()
        except (OSError, WriterError) as exc:
            self._cleanup()
            raise BagError(f"{self.path}: cannot create bag ({exc})") from exc
        return self

    def connection(self, topic: str, msgtype: str, like: Connection | None = None,
                   msgdef: str | None = None, rihs01: str | None = None) -> Connection:
        """The connection for (topic, type), added on first use. The message definition
        comes from ``msgdef`` + ``rihs01``, else from ``like`` (an input connection, whose QoS
        is copied too: types outside the typestore survive), else from the typestore."""
        key = (topic, msgtype)
        if key not in self._connections:
            assert self._writer is not None
            if msgdef is None and like is not None and like.msgdef.data:
                if like.digest:
                    msgdef, rihs01 = like.msgdef.data, like.digest
                elif msgtype not in TYPESTORE.types:   # an MCAP schema without its hash
                    msgdef, rihs01 = like.msgdef.data, _rihs01(like.msgdef.data, msgtype,
                                                               topic)
            kwargs: dict[str, Any] = {"msgdef": msgdef, "rihs01": rihs01}
            if msgdef is None or rihs01 is None:
                if msgtype not in TYPESTORE.types:
                    raise BagError(f"topic {topic}: message type {msgtype} is unknown to the "
                                   f"ROS 2 Jazzy typestore and no definition was given")
                kwargs = {"typestore": TYPESTORE}
            qos = like.ext.offered_qos_profiles if like is not None else []
            self._connections[key] = self._writer.add_connection(
                topic, msgtype, offered_qos_profiles=qos, **kwargs)
            self.counts.setdefault(topic, 0)
        return self._connections[key]

    def write(self, connection: Connection, log_time_ns: int, raw: bytes | memoryview) -> None:
        assert self._writer is not None
        self._writer.write(connection, int(log_time_ns), raw)
        self.counts[connection.topic] += 1
        self._unflushed += 1

    def write_message(self, topic: str, msgtype: str, log_time_ns: int, msg: Any) -> None:
        """Serialise a rosbags message and write it."""
        self.write(self.connection(topic, msgtype), log_time_ns,
                   TYPESTORE.serialize_cdr(msg, msgtype))

    def flush(self) -> None:
        """Hand the messages written since the last flush to the storage file (mcap: the
        pending chunk, whole, to the file; sqlite3: a commit), so that a process killed later
        leaves them readable by :func:`.reindex.salvage`. Not fsync: a power cut may lose them."""
        assert self._writer is not None
        if not self._unflushed:
            return
        storage = self._writer.storage
        try:
            if isinstance(storage, McapWriter):
                storage.close_chunk()
                storage.bio.flush()
            else:
                storage.conn.commit()
        except (OSError, sqlite3.Error) as exc:
            raise BagError(f"{self.path}: cannot write bag ({exc})") from exc
        self._unflushed = 0

    def __exit__(self, exc_type, exc, tb) -> bool:
        interrupted = exc_type is not None and issubclass(exc_type, KeyboardInterrupt)
        if exc_type is None or (interrupted and self.finish_on_interrupt) or (
                self.incremental and any(self.counts.values())):
            self.close()
        else:
            self.abort()
        return False

    def abort(self) -> None:
        """Drop the bag: nothing new appears at the target path."""
        if self._writer is not None:
            with suppress(Exception):
                self._writer.abort()
            if self.incremental:
                shutil.rmtree(self.path, ignore_errors=True)
        self._cleanup()

    def close(self) -> None:
        """Finish the bag and rename it into place."""
        assert self._writer is not None
        try:
            self._writer.close()
            if self._tmp is not None:
                self._move_into_place(self._tmp / self.path.name)
        except (OSError, WriterError) as exc:
            self._cleanup()
            raise BagError(f"{self.path}: cannot finish bag ({exc})") from exc
        self._cleanup()

    def _move_into_place(self, finished: Path) -> None:
        """Rename ``finished`` to the target; an old bag there (``overwrite``) is moved into
        the temporary directory first, and back if the rename fails."""
        assert self._tmp is not None
        if not (self.overwrite and os.path.lexists(self.path)):
            os.replace(finished, self.path)
            return
        old = self._tmp / "replaced"
        os.replace(self.path, old)
        try:
            os.replace(finished, self.path)
        except OSError:
            os.replace(old, self.path)
            raise

    def _cleanup(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None
