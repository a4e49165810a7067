"""``~/snapshot``'s job without DDS traffic: what it refuses and why, in one line, and the
write it hands its thread."""

from __future__ import annotations

import pytest
import rclpy
from node_harness import header, image_msg

from affordance_ros.ros import snapshot_service
from affordance_ros.ros.snapshot_service import SnapshotJob, snapshot_error, snapshot_job


@pytest.mark.parametrize(("exc", "expected"), [
    (PermissionError(13, "Permission denied", "/data/images"),
     "cannot write /data/images: Permission denied"),
    (ValueError("first line\nsecond line"), "first line"),
    (RuntimeError(), "RuntimeError"),   # no message: its class, not an IndexError
])
def test_a_failed_snapshot_answers_one_line(exc, expected):
    assert snapshot_error(exc) == expected


@pytest.fixture
def node():
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=0)
    made = rclpy.create_node("affordance", namespace="/snap", context=context)
    for name, value in (("snapshot_dir", ""), ("snapshot_object_id", "mug_02"),
                        ("snapshot_split", "eval")):
        made.declare_parameter(name, value)
    yield made
    made.destroy_node()
    rclpy.try_shutdown(context=context)


def _job(node, msgs):
    return snapshot_job(node, msgs, "image", partners=("depth",), compressed=False,
                        max_pixels=None, mode="full", input_size=224)


def test_the_job_refuses_without_a_directory_or_a_frame(node, tmp_path):
    import numpy as np

    image = image_msg(np.zeros((4, 4, 3), np.uint8), "rgb8", header(5, 7))
    assert _job(node, {"image": image}) == (
        "snapshot_dir is not set (ros2 param set /snap/affordance snapshot_dir DATA_DIR)")
    node.set_parameters([rclpy.parameter.Parameter("snapshot_dir", value=str(tmp_path))])
    assert _job(node, {"image": None}) == "no frame has arrived on /snap/image yet"


def test_the_job_writes_the_frame_it_was_given(node, tmp_path, monkeypatch):
    import numpy as np

    calls = []
    monkeypatch.setattr(snapshot_service, "write_snapshot",
                        lambda *args, **kwargs: calls.append((args, kwargs)) or ("x", []))
    node.set_parameters([rclpy.parameter.Parameter("snapshot_dir", value=str(tmp_path))])
    image = image_msg(np.zeros((4, 4, 3), np.uint8), "rgb8", header(5, 7))
    job = _job(node, {"image": image})
    assert isinstance(job, SnapshotJob) and job.root == str(tmp_path)
    assert job.partners == ("depth",) and not calls  # taken now, written on the thread
    assert job.write() == ("x", [])
    (root, object_id, split, msgs, source), kwargs = calls[0]
    assert (root, object_id, split) == (str(tmp_path), "mug_02", "eval")
    assert msgs == {"image": image}
    assert source == "/snap/affordance:/snap/image@5.000000007"
    assert kwargs == {"compressed": False, "max_pixels": None, "mode": "full",
                      "input_size": 224}
