"""QoS of the node's inputs and outputs: reliability matching, ``qos_overrides`` given in a
params file (read back with the graph API, live DDS), a malformed override."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from node_harness import Collector, header, image_msg, overrides, ros_session
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image

from affordance_ros.ros.node import AffordanceNode
from affordance_ros.ros.transport import (
    matched_reliability,
    override_name,
    overriding,
    unmatched_overrides,
)

RELIABLE, BEST_EFFORT = ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT


def test_matched_reliability():
    def publishers(*policies):
        return [SimpleNamespace(qos_profile=QoSProfile(depth=1, reliability=p))
                for p in policies]

    assert matched_reliability([]) is None
    assert matched_reliability(publishers(RELIABLE, RELIABLE)) == RELIABLE
    assert matched_reliability(publishers(RELIABLE, BEST_EFFORT)) == BEST_EFFORT


def test_override_names_and_policies():
    assert override_name("/cam/image", "subscription", "reliability") == \
        "qos_overrides./cam/image.subscription.reliability"
    assert [p.name for p in overriding().policy_kinds] == ["HISTORY", "DEPTH", "RELIABILITY"]
    assert [p.name for p in overriding(reliability=False).policy_kinds] == ["HISTORY", "DEPTH"]


def _params_file(tmp_path, text: str) -> str:
    path = tmp_path / "qos.yaml"
    path.write_text(text)
    return str(path)


def test_a_params_file_override_sets_the_qos_and_beats_image_reliability(
        tiny_dinov2_dir, tmp_path, capfd):
    """qos_overrides in a params file: the image subscription is best-effort with depth 7
    although image_reliability says reliable (the override wins), it receives a best-effort
    camera, and a publisher's override shows in the graph too; one for a topic the node
    does not have is named."""
    params = _params_file(tmp_path, """\
/qos/affordance:
  ros__parameters:
    qos_overrides:
      /qos/image:
        subscription:
          reliability: best_effort
          depth: 7
      /qos/affordance/top_k_poses:
        publisher:
          reliability: best_effort
      /qos/imag:
        subscription:
          depth: 2
""")

    def make(context):
        return [AffordanceNode(context=context, namespace="/qos",
                               cli_args=["--ros-args", "--params-file", params],
                               parameter_overrides=overrides(str(tiny_dinov2_dir),
                                                             image_reliability="reliable"))]

    with ros_session(make) as session:
        node, client = session.nodes[0], session.client
        assert node.input_qos == {"image": "best_effort (override)"}
        assert node.get_parameter(
            "qos_overrides./qos/image.subscription.depth").value == 7
        [subscription] = client.get_subscriptions_info_by_topic("/qos/image")
        assert subscription.qos_profile.reliability == BEST_EFFORT
        [poses] = client.get_publishers_info_by_topic("/qos/affordance/top_k_poses")
        assert poses.qos_profile.reliability == BEST_EFFORT
        [heatmap] = client.get_publishers_info_by_topic("/qos/affordance/heatmap")
        assert heatmap.qos_profile.reliability == RELIABLE  # not overridden
        out = Collector(client, "/qos/affordance", outputs=("heatmap",))
        camera = client.create_publisher(Image, "/qos/image",
                                         QoSProfile(depth=1, reliability=BEST_EFFORT))
        frame = np.full((28, 28, 3), 90, np.uint8)
        msg = image_msg(frame, "rgb8", header(3))
        assert "heatmap" in out.wait((3, 0), ("heatmap",), lambda: camera.publish(msg))
    err = capfd.readouterr().err
    assert "qos_overrides./qos/imag.subscription.depth matches no topic of the node, ignored; "\
        "did you mean qos_overrides./qos/image.subscription.depth?" in err, err
    assert err.count("matches no topic") == 1, err


def test_a_malformed_reliability_override_fails_the_activation_in_one_line(tiny_dinov2_dir):
    import rclpy

    from affordance_ros.ros.params import NodeError

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=0)
    try:
        with pytest.raises(NodeError, match=r"^activate failed: parameter "
                           r"qos_overrides\./odd/image\.subscription\.reliability: 'sometimes' "
                           r"is not one of best_effort, reliable$"):
            AffordanceNode(context=context, namespace="/odd", parameter_overrides=[
                *overrides(str(tiny_dinov2_dir)),
                rclpy.parameter.Parameter("qos_overrides./odd/image.subscription.reliability",
                                          value="sometimes")])
    finally:
        rclpy.try_shutdown(context=context)


def test_an_override_no_entity_reads_is_named_with_the_closest():
    given = ["qos_overrides./imag.subscription.reliability",
             "qos_overrides./image.subscription.depth", "top_k",
             "qos_overrides./affordance/heatmap.publisher.durability"]
    assert unmatched_overrides(given, ["/image"], ["/affordance/heatmap"]) == [
        "qos_overrides./affordance/heatmap.publisher.durability: durability cannot be "
        "overridden, ignored (only history, depth, reliability)",
        "qos_overrides./imag.subscription.reliability matches no topic of the node, ignored; "
        "did you mean qos_overrides./image.subscription.reliability?"]
