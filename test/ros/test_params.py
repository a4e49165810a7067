"""The node's parameters without a running model: task names, checks beyond the ROS
descriptors, the settings a run-time change reaches, qos_overrides not warned as unknown."""

from __future__ import annotations

import pytest
import rclpy
from rclpy.parameter import Parameter

from affordance_ros.config import PARAMETERS, load_defaults
from affordance_ros.core.pipeline import PipelineSettings
from affordance_ros.ros import params
from affordance_ros.ros.params import NodeError, parameter_problem, parse_tasks


def test_task_names_must_be_topic_tokens():
    assert parse_tasks(" cut, graspable ,") == ["cut", "graspable"] and parse_tasks("") == []
    with pytest.raises(NodeError, match="parameter tasks: 'a/b' is not a task name"):
        parse_tasks("graspable,a/b")


def test_parameter_problems_are_one_line():
    assert parameter_problem("top_k", 5) is None
    assert parameter_problem("dtype", "float8") == \
        "parameter dtype: 'float8' is not one of auto, float32, bfloat16, float16, int8"
    assert parameter_problem("tasks", "cut,a/b").startswith("parameter tasks: 'a/b' is not a task ")
    assert "snapshot_object_id" in parameter_problem("snapshot_object_id", "no id")
    assert parameter_problem("autostart", "yes") == \
        "parameter autostart: 'yes' is not true or false"


def test_a_change_reaches_the_frame_settings_and_the_pipeline():
    from types import SimpleNamespace

    settings = params.FrameSettings.from_settings(load_defaults())
    before = PipelineSettings.from_settings(load_defaults())
    pipeline = SimpleNamespace(settings=before)
    settings.apply({"top_k": 9, "min_separation": 3, "gripper_palm_depth": 0.02,
                    "max_pixels": 100, "depth_slop": 0.2, "publish_overlay": False}, pipeline)
    # one new value swapped in whole; the old one (a frame in flight's) is as it was
    assert pipeline.settings == before.changed({"top_k": 9, "min_separation": 3.0,
                                                "gripper_palm_depth": 0.02})
    assert (pipeline.settings.top_k, pipeline.settings.grasp.min_separation,
            pipeline.settings.gripper.palm_depth) == (9, 3.0, 0.02)
    assert before == PipelineSettings.from_settings(load_defaults())
    assert (settings.max_pixels, settings.depth_slop, settings.publish_overlay) == \
        (100, 0.2, False)
    kept = pipeline.settings
    settings.apply({"max_pixels": 8}, pipeline)   # no pipeline setting: nothing swapped
    assert pipeline.settings is kept
    settings.apply({"max_pixels": 7}, None)  # unconfigured: no pipeline yet
    assert settings.max_pixels == 7


@pytest.fixture
def context():
    made = rclpy.Context()
    rclpy.init(context=made, domain_id=0)
    yield made
    rclpy.try_shutdown(context=made)


def test_declared_with_the_yaml_defaults_and_checked(context, capfd):
    node = rclpy.create_node("affordance", context=context, parameter_overrides=[
        Parameter("qos_overrides./image.subscription.depth", value=4),
        Parameter("topk", value=3), Parameter("tasks", value="a/b")])
    try:
        params.declare_parameters(node)
        defaults = load_defaults()
        assert {n: node.get_parameter(n).value for n in PARAMETERS if n != "tasks"} == \
            {n: v for n, v in defaults.items() if n != "tasks"}
        assert node.get_parameter("autostart").value is True
        with pytest.raises(NodeError, match="'a/b' is not a task name"):
            params.checked_settings(node)
    finally:
        node.destroy_node()
    err = capfd.readouterr().err
    assert "unknown parameter topk ignored; did you mean top_k?" in err
    assert "qos_overrides" not in err  # declared by rclpy when the subscription is made
