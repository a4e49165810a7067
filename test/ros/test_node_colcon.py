"""What `colcon build` + `ros2 run affordance node` do, without ros2cli: build the package as
ament_python into a temporary workspace, resolve it through the ament index, start
``lib/affordance/node`` with remaps and the installed params file, receive a heatmap."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest
from node_harness import Collector, header, image_msg, ros_environment, ros_session
from sensor_msgs.msg import Image

from affordance_ros.ros.transport import PROFILE_VARIABLES

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """A colcon workspace with the repository built (isolated install layout)."""
    ws = tmp_path_factory.mktemp("colcon_ws")
    colcon = Path(sys.executable).with_name("colcon")
    done = subprocess.run(
        [str(colcon), "--log-base", str(ws / "log"), "build", "--base-paths", str(REPO),
         "--build-base", str(ws / "build"), "--install-base", str(ws / "install")],
        cwd=ws, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return ws


def test_colcon_builds_an_ament_python_package(workspace):
    log = (workspace / "log" / "latest_build" / "logger_all.log").read_text()
    assert "with type 'ros.ament_python' and name 'affordance'" in log  # package.xml parsed
    assert "with build type 'ament_python'" in log
    prefix = workspace / "install" / "affordance"
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" /
            "affordance").is_file()
    assert (prefix / "share" / "affordance" / "package.xml").is_file()
    assert (prefix / "share" / "affordance" / "config" / "affordance.yaml").is_file()
    from affordance_ros.core.default_head import SHIPPED_HEAD, SHIPPED_NOTE, SHIPPED_RECORD

    installed = _site_packages(prefix) / "affordance_ros" / "heads"
    for path in (SHIPPED_HEAD, SHIPPED_RECORD, SHIPPED_NOTE):   # the shipped head, beside
        assert (installed / path.name).read_bytes() == path.read_bytes(), path.name


def _site_packages(prefix: Path) -> Path:
    relative = Path(sysconfig.get_path("purelib")).relative_to(sys.prefix)
    return prefix / relative


def test_ros2_run_equivalent_receives_a_heatmap(workspace, tiny_dinov2_dir, monkeypatch,
                                               tmp_path):
    import torch
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    from affordance_ros.core.head import Head, HeadInfo, ScoringHead, save_head

    monkeypatch.setenv("AMENT_PREFIX_PATH", str(workspace / "install" / "affordance"))
    prefix = Path(get_package_prefix("affordance"))
    executable = prefix / "lib" / "affordance" / "node"
    assert os.access(executable, os.X_OK)
    params = Path(get_package_share_directory("affordance")) / "config" / "affordance.yaml"
    # What the colcon setup files would set: the install's site-packages and the prefix.
    env = dict(os.environ, **ros_environment(), AMENT_PREFIX_PATH=str(prefix),
               PYTHONPATH=os.pathsep.join([str(_site_packages(prefix)),
                                           os.environ.get("PYTHONPATH", "")]),
               PYTHONUNBUFFERED="1")
    # A user's shell: no Fast DDS profile of their own (an in-process entry_point.main of an
    # earlier test sets one in pytest's environment, as it does for its process).
    for name in PROFILE_VARIABLES:
        env.pop(name, None)
    where = subprocess.run([sys.executable, "-c", "import affordance_ros; "
                            "print(affordance_ros.__file__)"], env=env, cwd=workspace,
                           capture_output=True, text=True, check=True).stdout
    assert where.startswith(str(prefix)), where  # the installed copy, not the source tree

    torch.manual_seed(0)
    head = save_head(Head(ScoringHead(32), HeadInfo(str(tiny_dinov2_dir), 32, mode="full")),
                     tmp_path / "head.safetensors")
    # --params-file first: a later source overrides an earlier one, as in `ros2 run`.
    command = [str(executable), "--ros-args", "-r", "image:=/cam/image_raw",
               "--params-file", str(params), "-p", f"backbone:={tiny_dinov2_dir}",
               "-p", "dtype:=float32", "-p", "device:=cpu", "-p", f"head:={head}"]
    process = subprocess.Popen(command, env=env, cwd=workspace, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        with ros_session(lambda context: []) as session:
            collector = Collector(session.client, "/affordance", outputs=("heatmap",))
            publisher = session.client.create_publisher(Image, "/cam/image_raw", 10)
            rgb = np.random.default_rng(0).integers(0, 256, (30, 40, 3), dtype=np.uint8)
            msg = image_msg(rgb, "rgb8", header(77, 9, "colcon_cam"))

            def send():
                assert process.poll() is None, process.stdout.read()
                publisher.publish(msg)

            got = collector.wait((77, 9), ("heatmap",), send, timeout=90)
            heat = got["heatmap"]
            assert (heat.height, heat.width, heat.encoding) == (30, 40, "32FC1")
            assert heat.header.frame_id == "colcon_cam"
            values = collector.wait_diagnostics(
                lambda v: int(v["frames published"]) >= 1, "affordance: frames")
            assert values["head"] == str(head)
    finally:
        process.send_signal(signal.SIGINT)
        try:
            output, _ = process.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            output, _ = process.communicate()
            pytest.fail(f"node did not stop on SIGINT:\n{output[-2000:]}")
    assert process.returncode == 0, output[-2000:]
    assert "listening on /cam/image_raw" in output
    # the installed transport profile, found through the ament index
    assert f"Fast DDS profile: {prefix}/share/affordance/config/fastdds_large_frames.xml" \
        in output, output[-2000:]


def test_cli_node_reports_a_bad_parameter_in_one_line():
    done = subprocess.run([sys.executable, "-m", "affordance_ros.cli", "node", "--ros-args",
                           "-p", "top_k:=0"], env=dict(os.environ, **ros_environment()),
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("affordance node: error:")
    assert "top_k" in lines[0] and "out of range" in lines[0]


def test_pip_layout_has_no_generic_node_executable():
    """pip installs console scripts only: `affordance`, never a bare `node` on PATH."""
    from importlib.metadata import entry_points

    names = {ep.name for ep in entry_points(group="console_scripts")
             if ep.value.startswith("affordance_ros")}
    assert names == {"affordance"}
