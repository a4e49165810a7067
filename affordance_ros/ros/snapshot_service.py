"""``~/snapshot`` (std_srvs/Trigger): the node's newest frame into a data directory, written
on a thread of its own so neither the executor nor a model worker waits on the disk.

The node says what to write (:func:`snapshot_job`: the messages taken on the executor, or
why it refuses); :class:`SnapshotService` answers the request, runs the write on its thread
and waits for it without holding the executor (the thread wakes it), so frames, parameters
and diagnostics go on meanwhile.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.task import Future
from std_srvs.srv import Trigger

from ..errors import AffordanceError
from .snapshot import write_snapshot

SERVICE = "~/snapshot"


def snapshot_error(exc: Exception) -> str:
    """A failed snapshot's reason in one line: a file-system error names the path."""
    if isinstance(exc, OSError) and exc.strerror:
        where = f" {exc.filename}" if exc.filename else ""
        return f"cannot write{where}: {exc.strerror}"
    return next(iter(str(exc).splitlines()), type(exc).__name__)


@dataclass(frozen=True)
class SnapshotJob:
    """A snapshot to write: where, the write itself, and which partners were asked for."""

    root: str
    write: Callable[[], tuple[str, list[str]]]
    partners: tuple[str, ...]


def snapshot_job(node: Node, msgs: Mapping[str, Any], image_topic: str, *,
                 partners: tuple[str, ...], compressed: bool, max_pixels: int, mode: str,
                 input_size: int) -> SnapshotJob | str:
    """The write of ``msgs`` (the newest image and the partners found for it) as the next
    view of ``snapshot_object_id`` in ``snapshot_dir``, or why not."""
    root = str(node.get_parameter("snapshot_dir").value)
    if not root:
        return ("snapshot_dir is not set (ros2 param set "
                f"{node.get_fully_qualified_name()} snapshot_dir DATA_DIR)")
    image = msgs.get("image")
    if image is None:
        return f"no frame has arrived on {node.resolve_topic_name(image_topic)} yet"
    stamp = image.header.stamp
    source = (f"{node.get_fully_qualified_name()}:{node.resolve_topic_name(image_topic)}"
              f"@{stamp.sec}.{stamp.nanosec:09d}")
    return SnapshotJob(root, functools.partial(
        write_snapshot, root, str(node.get_parameter("snapshot_object_id").value),
        str(node.get_parameter("snapshot_split").value), dict(msgs), source,
        compressed=compressed, max_pixels=max_pixels, mode=mode, input_size=input_size),
        partners)


class SnapshotService:
    """The ``~/snapshot`` service of ``node``; ``job()`` gives what to write or a reason."""

    def __init__(self, node: Node, job: Callable[[], SnapshotJob | str]) -> None:
        self._node, self._job = node, job
        # Decodes and writes snapshots (no torch); its thread starts with the first one.
        self._writer = ThreadPoolExecutor(1, thread_name_prefix="affordance-snapshot")
        # A group of its own: while a snapshot is written, the image callback (the node's
        # default group) goes on.
        self.service = node.create_service(Trigger, SERVICE, self._on_request,
                                           callback_group=MutuallyExclusiveCallbackGroup())

    def close(self) -> None:
        """Finish a snapshot being written and join the writer thread."""
        self._writer.shutdown(wait=True)

    async def _on_request(self, request: Trigger.Request, response: Trigger.Response
                          ) -> Trigger.Response:
        """Answer with the image path written, or refuse (success false) saying why."""
        job = self._job()
        if isinstance(job, str):
            return self._refused(response, job)
        done: Future = Future()
        executor = self._node.executor

        def run() -> None:
            try:
                done.set_result(job.write())
            except Exception as exc:  # answered below, whatever it is
                done.set_exception(exc)
            if executor is not None:
                executor.wake()

        try:
            self._writer.submit(run)
        except RuntimeError:  # the node is shutting down
            return self._refused(response, "the node is shutting down")
        try:
            image_path, written = await done
        except (AffordanceError, OSError) as exc:
            return self._refused(response, snapshot_error(exc))
        except Exception as exc:
            self._node.get_logger().error(f"snapshot failed: {type(exc).__name__}: {exc}")
            return self._refused(response, f"{type(exc).__name__}: {exc}")
        missing = [p for p in job.partners if p not in written]
        response.success = True
        response.message = image_path + (f" (without {' and '.join(missing)}: none within "
                                         f"depth_slop of the frame)" if missing else "")
        self._node.get_logger().info(f"snapshot: {response.message} in {job.root}")
        return response

    def _refused(self, response: Trigger.Response, reason: str) -> Trigger.Response:
        response.success, response.message = False, reason
        self._node.get_logger().warning(f"snapshot refused: {reason}")
        return response
