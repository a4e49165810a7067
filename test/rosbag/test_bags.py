"""Bag replay offline: round trips in both storages, bad bags, interrupted replays, the demo bag."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from affordance_ros import cli
from affordance_ros.config import load_defaults
from affordance_ros.core.encodings import (
    EncodingError,
    ImageFields,
    rgb_to_fields,
    scalar_to_fields,
)
from affordance_ros.core.geometry import Intrinsics, deproject
from affordance_ros.core.panels import comparison_tiles
from affordance_ros.core.pipeline import Pipeline, PipelineSettings, planner_grasps
from affordance_ros.learn import metrics
from affordance_ros.learn.parts import read_parts
from affordance_ros.ros.messages import CLOUD_FIELDS, OUTPUT_TYPES
from affordance_ros.rosbag import live as bag_live
from affordance_ros.rosbag import reindex as bag_reindex
from affordance_ros.rosbag import replay as bag_replay
from affordance_ros.rosbag import report as bag_report
from affordance_ros.rosbag import storage as bag_storage
from affordance_ros.synthetic import scenes

Msg = bag_storage.TYPESTORE.types
REPO = Path(__file__).resolve().parents[2]
IMAGE, DEPTH, INFO, LABELS = "/cam/image", "/cam/depth", "/cam/info", "/cam/graspable"
START_NS = 1_700_000_000 * 10**9
CLOUD_DTYPE = np.dtype([(name, "<f4") for name in CLOUD_FIELDS])


def _header(stamp_ns: int, frame_id: str = "cam_optical"):
    return Msg["std_msgs/msg/Header"](
        stamp=Msg["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
        frame_id=frame_id)


def _image(fields, stamp_ns: int):
    return Msg["sensor_msgs/msg/Image"](header=_header(stamp_ns), **fields.as_dict())


def _info(frame: scenes.SceneFrame, stamp_ns: int):
    cam = frame.camera
    roi = Msg["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                  do_rectify=False)
    return Msg["sensor_msgs/msg/CameraInfo"](
        header=_header(stamp_ns), height=cam.height, width=cam.width, distortion_model="",
        d=np.zeros(0), k=np.array(cam.k), r=np.eye(3).ravel(), p=np.zeros(12), binning_x=0,
        binning_y=0, roi=roi)


@pytest.fixture(scope="module")
def scene_frames() -> list[scenes.SceneFrame]:
    return list(scenes.sequence(5, n_scenes=1, frames_per_scene=3, width=128, height=96))


def write_scene_bag(path: Path, frames, storage: str = "mcap", compress: bool = False,
                    replace: dict[tuple[str, int], ImageFields] | None = None) -> list[int]:
    """Image (rgb8), depth (stamped 2 ms later), camera_info and labels per frame, plus a
    custom-type topic; ``replace`` swaps in other fields for (topic, frame index). Returns
    the image receive times."""
    replace = replace or {}
    log_times = []
    with bag_storage.BagWriter(path, storage, compress) as writer:
        custom = writer.connection("/custom", "my_pkg/msg/Blob", msgdef="int32 x",
                                   rihs01="RIHS01_" + "ab" * 32)
        for i, frame in enumerate(frames):
            stamp = START_NS + i * 200_000_000
            log = stamp + 10_000_000
            log_times.append(log)
            writer.write_message(IMAGE, "sensor_msgs/msg/Image", log,
                                 _image(rgb_to_fields(frame.rgb), stamp))
            depth = replace.get((DEPTH, i), scalar_to_fields(frame.depth_mm))
            writer.write_message(DEPTH, "sensor_msgs/msg/Image", log + 5_000_000,
                                 _image(depth, stamp + 2_000_000))
            writer.write_message(INFO, "sensor_msgs/msg/CameraInfo", log, _info(frame, stamp))
            labels = replace.get((LABELS, i), scalar_to_fields(frame.mask))
            writer.write_message(LABELS, "sensor_msgs/msg/Image", log, _image(labels, stamp))
            writer.write(custom, log, b"\x00\x01\x00\x00\x2a\x00\x00\x00")
    return log_times


def read_bag(path: Path) -> dict[str, list[tuple[int, object]]]:
    out: dict[str, list[tuple[int, object]]] = {}
    with bag_storage.open_bag(path) as reader:
        for conn, log_time, raw in bag_storage.messages(reader, path):
            msg = bag_storage.deserialize(raw, conn.msgtype, conn.topic) \
                if conn.msgtype in bag_storage.TYPESTORE.types else bytes(raw)
            out.setdefault(conn.topic, []).append((log_time, msg))
    return out


def _replay(src: Path, dst: Path, pipeline: Pipeline, **kwargs) -> bag_report.ReplayResult:
    return bag_replay.replay(src, dst, pipeline, image_topic=IMAGE, depth_topic=DEPTH,
                       camera_info_topic=INFO, labels_topic=LABELS, progress=False, **kwargs)


@pytest.fixture(scope="module")
def pipeline(tiny_backbone) -> Pipeline:
    return Pipeline(tiny_backbone, None,
                    PipelineSettings.from_settings({"top_k": 5, "min_separation": 10.0}))


def test_panel_tiles_show_each_scorer_with_the_picks_the_node_publishes(pipeline,
                                                                       scene_frames):
    """Replay panels, `affordance heatmap` panels: one function, the node's top-K settings."""
    import torch

    from affordance_ros.core.head import Head, HeadInfo, ScoringHead

    rgb = scene_frames[0].rgb
    result = pipeline.process(rgb, want_overlay=True)
    tiles, titles = comparison_tiles(pipeline, rgb, result)
    assert titles == ["RGB", "DINO-norm baseline"]
    np.testing.assert_array_equal(tiles[1], result.overlay)  # the baseline is the scorer
    torch.manual_seed(0)
    backbone = pipeline.backbone
    head = Head(ScoringHead(backbone.feature_dim).eval(),
                HeadInfo(backbone=backbone.spec, feature_dim=backbone.feature_dim))
    with_head = Pipeline(backbone, head, pipeline.settings)
    scored = with_head.process(rgb, want_overlay=True)
    tiles, titles = comparison_tiles(with_head, rgb, scored)
    assert titles == ["RGB", "DINO-norm baseline", "head"]
    np.testing.assert_array_equal(tiles[1], result.overlay)
    np.testing.assert_array_equal(tiles[2], scored.overlay)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip_counts_headers_encodings_values(tmp_path, scene_frames, pipeline, storage):
    src, dst = tmp_path / "in", tmp_path / "out"
    log_times = write_scene_bag(src, scene_frames, storage)
    result = _replay(src, dst, pipeline, storage=storage, png_dir=tmp_path / "png")
    assert (dst / f"out.{'mcap' if storage == 'mcap' else 'db3'}").is_file()
    assert not result.interrupted and not result.rejected and len(result.frames) == 3
    out = read_bag(dst)
    inputs = read_bag(src)
    assert set(out) == set(inputs) | {f"/affordance/{n}" for n in OUTPUT_TYPES}
    for topic, items in inputs.items():  # input topics copied as they were
        assert [t for t, _ in out[topic]] == [t for t, _ in items]
    assert out["/custom"][0][1] == inputs["/custom"][0][1]
    for i, frame in enumerate(scene_frames):
        image_header = inputs[IMAGE][i][1].header
        outputs = {name: out[f"/affordance/{name}"][i] for name in OUTPUT_TYPES}
        for name, (log_time, msg) in outputs.items():
            assert log_time == log_times[i]
            for stamped in msg.markers if name == "grasp_markers" else [msg]:
                assert stamped.header == image_header
        heat, overlay = outputs["heatmap"][1], outputs["overlay"][1]
        assert (heat.encoding, heat.height, heat.width) == ("32FC1", 96, 128)
        assert (overlay.encoding, overlay.step) == ("bgr8", 128 * 3)
        expected = pipeline.process(frame.rgb)
        values = np.frombuffer(heat.data.tobytes(), "<f4").reshape(96, 128)
        np.testing.assert_array_equal(values, expected.heatmap)
        cloud = outputs["top_k"][1]
        assert [f.name for f in cloud.fields] == list(CLOUD_FIELDS) and not cloud.is_dense
        points = np.frombuffer(cloud.data.tobytes(), CLOUD_DTYPE)
        assert [(p.u, p.v) for p in expected.picks] == list(zip(points["u"], points["v"],
                                                               strict=True))
        assert np.all(np.diff(points["score"]) <= 0)
        depth_m = frame.depth_mm.astype(np.float32) / 1000
        depth_m[frame.depth_mm == 0] = np.nan
        xyz = deproject(points["u"].astype(int), points["v"].astype(int), depth_m,
                        Intrinsics.from_k(frame.camera.k), (96, 128))
        np.testing.assert_allclose(np.c_[points["x"], points["y"], points["z"]], xyz, rtol=1e-6)
        poses = outputs["top_k_poses"][1].poses
        np.testing.assert_allclose([[p.position.x, p.position.y, p.position.z] for p in poses],
                                   xyz, rtol=1e-6)
        # the 3D grasps free of the depth (clearance > 0), as the cloud's quaternions
        grasps = outputs["grasps"][1].poses
        assert np.isfinite(points["width"]).sum() > 0
        free = points["clearance"] > 0
        assert len(grasps) == free.sum()
        np.testing.assert_allclose(
            np.reshape([[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
                        for p in grasps], (-1, 4)),
            np.c_[points["qx"], points["qy"], points["qz"], points["qw"]][free], rtol=1e-6)
        assert len(outputs["grasp_markers"][1].markers) == len(grasps) + 1
    assert all(f.depth_used for f in result.frames)
    baseline = result.metric_means()["baseline"]
    assert baseline["n_frames"] == 3 and 0.0 <= baseline["auroc"] <= 1.0
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == \
        ["frame_0000.png", "frame_0001.png", "frame_0002.png"]


def test_report_has_timing_and_metrics(tmp_path, scene_frames, pipeline):
    write_scene_bag(tmp_path / "in", scene_frames)
    result = _replay(tmp_path / "in", tmp_path / "out", pipeline)
    bag_report.write_report(result, tmp_path / "r.md", tmp_path / "r.json")
    text = (tmp_path / "r.md").read_text()
    assert "| backbone |" in text and "DINO-norm baseline" in text and "AUROC" in text
    summary = result.summary()
    assert len(summary["per_frame"]) == 3 and summary["timing_ms"]["total"]["mean"] > 0


def _reject_constant(token: str) -> None:
    raise ValueError(f"not JSON: {token}")


def write_ungraspable_bag(path: Path, frames) -> None:
    """A scene bag whose masks mark nothing graspable: every patch metric is undefined."""
    empty = scalar_to_fields(np.zeros_like(frames[0].mask))
    write_scene_bag(path, frames, replace={(LABELS, i): empty for i in range(len(frames))})


def test_json_report_of_undefined_metrics_is_strict_json_with_null(tmp_path, scene_frames,
                                                                   pipeline):
    write_ungraspable_bag(tmp_path / "in", scene_frames)
    result = _replay(tmp_path / "in", tmp_path / "out", pipeline)
    bag_report.write_report(result, json_path=tmp_path / "r.json")
    report = json.loads((tmp_path / "r.json").read_text(), parse_constant=_reject_constant)
    names = ["score_gap", "top5", "top10", "auroc"]
    assert report["metrics"]["baseline"] == {**dict.fromkeys(names), "n_frames": 3}
    assert [f["metrics"] for f in report["per_frame"]] == \
        [{"baseline": dict.fromkeys(names)}] * 3


def test_labels_score_against_patch_fractions(scene_frames, pipeline):
    """Patch labels from a mask use the 30% pixel-fraction rule of the UMD import."""
    frame = scene_frames[0]
    result = pipeline.process(frame.rgb)
    msg = _image(scalar_to_fields(frame.mask), 0)
    geo = result.features.geometry
    labels = geo.graspable_patches(bag_replay.label_mask(msg, (geo.height, geo.width)))
    fraction = result.features.geometry.patch_pixel_fraction(frame.mask == 255)
    assert np.array_equal(labels, (fraction >= 0.3).astype(int)) and labels.sum() > 0
    perfect = metrics.patch_metrics(labels.astype(float), labels)
    assert perfect["auroc"] == 1.0 and perfect["score_gap"] == 1.0


def _stamp(i: int) -> str:
    """A frame's stamp as the replay report writes it."""
    return f"stamp {(START_NS + i * 200_000_000) / 1e9:.3f}"


def test_bad_label_frames_are_rejected_and_the_replay_goes_on(tmp_path, scene_frames,
                                                               pipeline):
    """A wrong-size mask (would fail patch labels and the panel) and a depth-encoded mask
    are each one rejection naming the label topic and frame; the other frames are scored
    and the output bag is whole."""
    half = scene_frames[1].mask[:48]
    write_scene_bag(tmp_path / "in", scene_frames, replace={
        (LABELS, 1): scalar_to_fields(half),
        (LABELS, 2): scalar_to_fields(scene_frames[2].mask.astype(np.float32))})
    result = _replay(tmp_path / "in", tmp_path / "out", pipeline, png_dir=tmp_path / "png")
    assert len(result.frames) == 3 and not result.interrupted
    assert len(result.rejected) == 2, result.rejected
    wrong_size, wrong_encoding = result.rejected
    assert wrong_size.startswith(f"{LABELS} {_stamp(1)} (frame 1): ")
    assert "mask is 128x48, colour is 128x96" in wrong_size
    assert wrong_encoding.startswith(f"{LABELS} {_stamp(2)} (frame 2): ")
    assert "32FC1" in wrong_encoding
    assert [sorted(f.metrics) for f in result.frames] == [["baseline"], [], []]
    assert result.metric_means()["baseline"]["n_frames"] == 1
    assert len(read_bag(tmp_path / "out")["/affordance/heatmap"]) == 3
    assert len(list((tmp_path / "png").iterdir())) == 3
    assert "## Rejected frames" in result.markdown()


def test_label_masks_that_are_not_mono8_are_rejected_and_the_replay_goes_on(
        tmp_path, scene_frames, pipeline):
    """Channel 0 of an rgb8 mask or the 0/255 values of a mono16 one are not a graspable
    mask: each frame is one rejection naming the encoding, the other frames are scored."""
    rgb = np.repeat(scene_frames[1].mask[..., None], 3, axis=2)
    mono16 = scene_frames[2].mask.astype("<u2")
    write_scene_bag(tmp_path / "in", scene_frames, replace={
        (LABELS, 1): rgb_to_fields(rgb),
        (LABELS, 2): ImageFields(96, 128, "mono16", 0, 128 * 2, mono16.tobytes())})
    result = _replay(tmp_path / "in", tmp_path / "out", pipeline)
    assert len(result.frames) == 3 and not result.interrupted
    assert result.rejected == [
        f"{LABELS} {_stamp(1)} (frame 1): label mask encoding 'rgb8': expected mono8 or 8UC1",
        f"{LABELS} {_stamp(2)} (frame 2): label mask encoding 'mono16': expected mono8 or "
        f"8UC1"]
    assert [sorted(f.metrics) for f in result.frames] == [["baseline"], [], []]
    assert len(read_bag(tmp_path / "out")["/affordance/heatmap"]) == 3


def test_an_8uc1_label_mask_is_read_as_mono8(scene_frames):
    mask = scene_frames[0].mask
    mono8 = scalar_to_fields(mask)
    generic = ImageFields(mono8.height, mono8.width, "8UC1", 0, mono8.step, mono8.data)
    np.testing.assert_array_equal(bag_replay.label_mask(_image(generic, 0), mask.shape),
                                  mask >= 128)


def test_rejected_depth_is_not_used_and_is_reported(tmp_path, scene_frames, pipeline):
    """Depth that attach_depth refuses (wrong size, a colour encoding) leaves the points NaN:
    the frame says depth was not used and the rejection is reported, as the node counts it."""
    write_scene_bag(tmp_path / "in", scene_frames, replace={
        (DEPTH, 1): scalar_to_fields(scene_frames[1].depth_mm[:48]),
        (DEPTH, 2): scalar_to_fields(scene_frames[2].mask)})  # mono8
    result = _replay(tmp_path / "in", tmp_path / "out", pipeline)
    assert [f.depth_used for f in result.frames] == [True, False, False]
    assert len(result.rejected) == 2, result.rejected
    wrong_size, wrong_encoding = result.rejected
    assert wrong_size == f"{DEPTH} {_stamp(1)} (frame 1): depth is 128x48, colour is 128x96"
    assert wrong_encoding.startswith(f"{DEPTH} {_stamp(2)} (frame 2): ")
    assert "colour encoding 'mono8' on a depth input" in wrong_encoding
    clouds = read_bag(tmp_path / "out")["/affordance/top_k"]
    for (_, cloud), used in zip(clouds, (True, False, False), strict=True):
        points = np.frombuffer(cloud.data.tobytes(), CLOUD_DTYPE)
        assert np.isnan(np.c_[points["x"], points["y"], points["z"]]).all() != used


def test_cli_replay_refuses_a_nan_camera_info_and_finishes(tmp_path, scene_frames, capsys,
                                                          tiny_dinov2_dir, monkeypatch):
    """A camera_info with a NaN fx is rejected (reported) like a zero K, the last good one
    is kept, and every frame still gets its heatmap and picks: no traceback, exit 0."""
    good = _info

    def nan_first(frame, stamp_ns):
        msg = good(frame, stamp_ns)
        if stamp_ns == START_NS + 200_000_000:
            msg.k = np.array([np.nan, *msg.k[1:]])
        return msg

    monkeypatch.setattr(sys.modules[__name__], "_info", nan_first)
    write_scene_bag(tmp_path / "in", scene_frames)
    code = cli.main(list(map(str, [
        "replay", tmp_path / "in", "-o", tmp_path / "out", "--image-topic", IMAGE,
        "--depth-topic", DEPTH, "--camera-info-topic", INFO, "--backbone", tiny_dinov2_dir,
        "--dtype", "float32", "--mode", "full", "--input-size", "224"])))
    err = capsys.readouterr().err
    assert code == 0, err
    assert "Traceback" not in err
    assert f"rejected {INFO}: camera_info: camera_info K must be 9 values with finite " \
           "positive fx" in err, err
    heatmaps = read_bag(tmp_path / "out")["/affordance/heatmap"]
    assert len(heatmaps) == len(scene_frames)


def test_cli_replay_reports_a_bad_label_frame_and_finishes(tmp_path, scene_frames, capsys,
                                                          tiny_dinov2_dir):
    write_scene_bag(tmp_path / "in", scene_frames,
                    replace={(LABELS, 0): scalar_to_fields(scene_frames[0].mask[:, :64])})
    code = cli.main(list(map(str, [
        "replay", tmp_path / "in", "-o", tmp_path / "out", "--image-topic", IMAGE,
        "--labels-topic", LABELS, "--png-dir", tmp_path / "png", "--backbone",
        tiny_dinov2_dir, "--dtype", "float32", "--mode", "full", "--input-size", "224"])))
    err = capsys.readouterr().err
    assert code == 0, err
    assert f"affordance: warning: rejected {LABELS} {_stamp(0)} (frame 0): " in err
    assert "Traceback" not in err and (tmp_path / "out").is_dir()


def test_cli_replay_prints_undefined_metrics_as_n_a(tmp_path, scene_frames, capsys,
                                                    tiny_dinov2_dir):
    write_ungraspable_bag(tmp_path / "in", scene_frames)
    code = cli.main(list(map(str, [
        "replay", tmp_path / "in", "-o", tmp_path / "out", "--image-topic", IMAGE,
        "--labels-topic", LABELS, "--backbone", tiny_dinov2_dir, "--dtype", "float32",
        "--mode", "full", "--input-size", "224"])))
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "baseline: score_gap=n/a, top5=n/a, top10=n/a, auroc=n/a, n_frames=3\n" in \
        captured.out


@pytest.mark.parametrize("option,target,problem", [
    ("--report", "/proc/x/r.md", "/proc is not writable"),
    ("--report", "{file}/r.md", "{file} is not a directory"),
    ("--json", "{file}/reports/r.json", "{file} is not a directory"),
    ("--png-dir", "{file}/png", "{file} is not a directory"),
    ("--png-dir", "/proc/x/png", "/proc is not writable")])
def test_cli_replay_refuses_unwritable_outputs_before_replaying(
        tmp_path, scene_frames, capsys, option, target, problem):
    """A report or panel that could not be written fails before the model loads or the bag
    is replayed (it failed at the end, leaving the output bag): one line naming both."""
    write_scene_bag(tmp_path / "in", scene_frames[:1])
    (tmp_path / "file").write_text("")
    target, problem = (text.format(file=tmp_path / "file") for text in (target, problem))
    code = cli.main(list(map(str, ["replay", tmp_path / "in", "-o", tmp_path / "out",
                                   "--image-topic", IMAGE, option, target])))
    captured = capsys.readouterr()
    assert code == 2 and captured.out == "", captured.out   # no "backbone: ..." line
    assert captured.err.startswith(f"affordance replay: error: {option} {target}: {problem}")
    assert len(captured.err.splitlines()) == 1, captured.err
    assert not (tmp_path / "out").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "in"]


def test_cli_replay_makes_missing_output_directories(tmp_path, scene_frames, capsys,
                                                     tiny_dinov2_dir):
    write_scene_bag(tmp_path / "in", scene_frames[:1])
    new = tmp_path / "new" / "deeper"
    code, err = _cli(capsys, "replay", tmp_path / "in", "-o", tmp_path / "out",
                     "--image-topic", IMAGE, "--report", new / "r.md", "--json", new / "r.json",
                     "--png-dir", new / "png", "--backbone", tiny_dinov2_dir, "--dtype",
                     "float32", "--mode", "full", "--input-size", "224")
    assert code == 0, err
    assert sorted(p.name for p in new.iterdir()) == ["png", "r.json", "r.md"]


def test_cli_replay_refuses_top_k_outside_the_node_range(tmp_path, scene_frames, capsys):
    write_scene_bag(tmp_path / "in", scene_frames[:1])
    code, err = _cli(capsys, "replay", tmp_path / "in", "-o", tmp_path / "out",
                     "--image-topic", IMAGE, "--top-k", "0")
    assert (code, err) == (2, "affordance replay: error: --top-k: 0 is outside 1 .. 100")
    assert not (tmp_path / "out").exists()


def test_cli_replay_refuses_depth_slop_outside_the_node_range(tmp_path, scene_frames, capsys):
    """The node refuses depth_slop -1; so does replay, which would then pair nothing."""
    write_scene_bag(tmp_path / "in", scene_frames[:1])
    code, err = _cli(capsys, "replay", tmp_path / "in", "-o", tmp_path / "out",
                     "--image-topic", IMAGE, "--depth-slop", "-1")
    assert (code, err) == (2, "affordance replay: error: --depth-slop: -1.0 is outside 0 .. 10")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_cli_replay_refuses_a_depth_topic_as_the_image_topic(tmp_path, scene_frames, capsys,
                                                              storage):
    """Not every frame rejected, "0 frames", exit 0: one line that says the topic is depth
    and which option takes it, before the model loads."""
    write_scene_bag(tmp_path / "in", scene_frames[:2], storage)
    code = cli.main(list(map(str, ["replay", tmp_path / "in", "-o", tmp_path / "out",
                                   "--image-topic", DEPTH])))
    captured = capsys.readouterr()
    assert code == 2 and captured.out == "", captured.out
    assert captured.err == (f"affordance replay: error: topic {DEPTH} holds depth images "
                            f"(16UC1), not colour: give it as --depth-topic (with "
                            f"--camera-info-topic) and a colour topic as --image-topic\n")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("encoding,depth", [
    ("16UC1", True), ("32FC1", True), ("16UC1; compressedDepth png", True),
    ("32FC1; compressedDepth rvl", True), ("compressedDepth", True), ("rgb8", False),
    ("mono16", False), ("jpeg", False), ("rgb8; jpeg compressed bgr8", False)])
def test_depth_encodings_and_formats(encoding, depth):
    assert bag_replay.is_depth_encoding(encoding) is depth


def test_cli_replay_refuses_a_report_path_that_is_a_directory(tmp_path, scene_frames, capsys):
    """It failed after the whole replay, leaving the output bag (a rerun: "exists")."""
    write_scene_bag(tmp_path / "in", scene_frames[:1])
    (tmp_path / "reports").mkdir()
    for option in ("--json", "--report"):
        code, err = _cli(capsys, "replay", tmp_path / "in", "-o", tmp_path / "out",
                         "--image-topic", IMAGE, option, tmp_path / "reports")
        assert (code, err) == (2, f"affordance replay: error: {option} {tmp_path / 'reports'}: "
                                  f"is a directory")
        assert not (tmp_path / "out").exists()


def test_cli_replay_overwrite_replaces_a_bag_and_nothing_else(tmp_path, scene_frames, capsys,
                                                              tiny_dinov2_dir):
    write_scene_bag(tmp_path / "in", scene_frames[:2])
    out = tmp_path / "out"
    shutil.copytree(tmp_path / "in", out)  # an old bag at the output
    (out / "in.mcap").rename(out / "out.mcap")
    argv = ["replay", tmp_path / "in", "-o", out, "--image-topic", IMAGE, "--backbone",
            tiny_dinov2_dir, "--dtype", "float32", "--mode", "full", "--input-size", "224"]
    code, err = _cli(capsys, *argv)
    assert (code, err) == (2, f"affordance replay: error: {out} exists already; remove it or "
                              f"choose another output, or add --overwrite")
    code, err = _cli(capsys, *argv[:3], tmp_path / "in", *argv[4:], "--overwrite")
    assert (code, err) == (2, f"affordance replay: error: -o {tmp_path / 'in'}: that is "
                              f"IN_BAG; choose another output")
    code, err = _cli(capsys, *argv, "--overwrite")
    assert code == 0, err
    assert len(read_bag(out)["/affordance/heatmap"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "out"]
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes.txt").write_text("keep")
    shutil.copytree(out, tmp_path / "mixed")
    (tmp_path / "mixed" / "thesis.tex").write_text("keep")
    for not_a_bag, holds in [("notes", "(empty)"), ("notes.txt", "notes.txt"),
                             ("mixed", "thesis.tex")]:
        code, err = _cli(capsys, *argv[:3], tmp_path / not_a_bag, *argv[4:], "--overwrite")
        assert (code, err) == (2, f"affordance replay: error: {tmp_path / not_a_bag} exists "
                                  f"and is not a rosbag2 bag directory (it holds {holds}); "
                                  f"only a bag is overwritten")
    assert (tmp_path / "notes").is_dir() and (tmp_path / "notes.txt").read_text() == "keep"
    assert (tmp_path / "mixed" / "thesis.tex").read_text() == "keep"


def test_overwrite_keeps_the_old_bag_until_the_new_one_is_finished(tmp_path, scene_frames,
                                                                   pipeline):
    write_scene_bag(tmp_path / "in", scene_frames)
    _replay(tmp_path / "in", tmp_path / "out", pipeline)
    before = read_raw(tmp_path / "out")

    def fail(record):
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        _replay(tmp_path / "in", tmp_path / "out", pipeline, overwrite=True, on_frame=fail)
    assert read_raw(tmp_path / "out") == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "out"]


def test_encoding_errors_are_user_errors(tmp_path, scene_frames, capsys, tiny_dinov2_dir,
                                         monkeypatch):
    def undecodable(*_args, **_kwargs):
        raise EncodingError("compressed jpeg ('jpeg', 9 bytes): data is BMP, not JPEG")

    write_scene_bag(tmp_path / "in", scene_frames[:1])
    monkeypatch.setattr(bag_replay, "replay", undecodable)
    code, err = _cli(capsys, "replay", tmp_path / "in", "-o", tmp_path / "out",
                     "--image-topic", IMAGE, "--backbone", tiny_dinov2_dir, "--dtype", "float32",
                     "--head", "baseline")
    assert code == 2
    assert err == "affordance replay: error: compressed jpeg ('jpeg', 9 bytes): data is BMP, " \
                  "not JPEG"


def test_interrupted_replay_leaves_a_valid_bag(tmp_path, scene_frames, pipeline):
    write_scene_bag(tmp_path / "in", scene_frames)

    def stop_after_two(record):
        if record.index == 1:
            raise KeyboardInterrupt

    result = _replay(tmp_path / "in", tmp_path / "out", pipeline, on_frame=stop_after_two)
    assert result.interrupted and len(result.frames) == 2
    out = read_bag(tmp_path / "out")
    assert len(out["/affordance/heatmap"]) == len(out["/affordance/top_k"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "out"]  # no temp dir left


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_stops_after_the_frame_and_finishes_the_bag(tmp_path, scene_frames,
                                                                  pipeline, signum):
    """A real Ctrl-C (SIGINT to this process) or SIGTERM (what timeout, systemd, docker and
    launch send) mid-replay: the frame in hand is completed, the bag is closed and renamed
    into place, nothing half-written remains."""
    write_scene_bag(tmp_path / "in", scene_frames)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def stop(record):
        if record.index == 0:
            os.kill(os.getpid(), signum)

    result = _replay(tmp_path / "in", tmp_path / "out", pipeline, on_frame=stop)
    assert result.interrupted and len(result.frames) >= 1
    assert len(read_bag(tmp_path / "out")["/affordance/heatmap"]) == len(result.frames)
    assert {s: signal.getsignal(s) for s in handlers} == handlers  # restored
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "out"]


def test_failed_replay_leaves_nothing(tmp_path, scene_frames, pipeline):
    write_scene_bag(tmp_path / "in", scene_frames)

    def fail(record):
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        _replay(tmp_path / "in", tmp_path / "out", pipeline, on_frame=fail)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]


def _cli(capsys, *argv) -> tuple[int, str]:
    code = cli.main(list(map(str, argv)))
    return code, capsys.readouterr().err.strip()


def _zero_middle(path: Path) -> None:
    """Overwrite 4 kB in the middle (inside a message or a compressed chunk)."""
    data = path.read_bytes()
    middle = len(data) // 2
    path.write_bytes(data[:middle] + bytes(4096) + data[middle + 4096:])


def _huge_first_length(path: Path) -> None:
    """The first record's length (after the 8-byte magic and its opcode) made 2^64 - 1 (an
    OverflowError inside rosbags)."""
    data = path.read_bytes()
    path.write_bytes(data[:9] + b"\xff" * 8 + data[17:])


def _truncate(path: Path, keep: float) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize("storage,suffix,compress", [
    ("mcap", "mcap", False), ("mcap", "mcap", True), ("sqlite3", "db3", False),
    ("sqlite3", "db3", True)])
def test_truncated_and_corrupt_bags_are_one_line_exit_2(tmp_path, scene_frames, capsys,
                                                        tiny_dinov2_dir, storage, suffix,
                                                        compress):
    src = tmp_path / "in"
    write_scene_bag(src, scene_frames, storage, compress)
    damages = [("truncated", lambda p: _truncate(p, 0.5)),
               ("garbage", lambda p: p.write_bytes(b"\x13\x37" * 5000)),
               ("huge_length", _huge_first_length),
               ("last_bytes_cut", lambda p: p.write_bytes(p.read_bytes()[:-31]))]
    if compress:  # zeroed pixels in an uncompressed mcap are not detectably damaged
        damages.append(("zeroed", _zero_middle))
    for name, damage in damages:
        bag = tmp_path / name
        shutil.copytree(src, bag)
        damage(bag / f"in.{suffix}")
        with pytest.raises(bag_storage.BagError, match=str(bag)):
            with bag_storage.open_bag(bag) as reader:
                list(bag_storage.messages(reader, bag))
        code, err = _cli(capsys, "replay", bag, "-o", tmp_path / f"{name}_out",
                         "--image-topic", IMAGE, "--backbone", tiny_dinov2_dir,
                         "--dtype", "float32")
        errors = [line for line in err.splitlines() if "error" in line]  # not the tqdm bar
        assert code == 2 and len(errors) == 1 and err.endswith(errors[0]), err
        assert f"{bag}: " in errors[0] and "bag" in errors[0]
        assert not (tmp_path / f"{name}_out").exists()


def test_a_bag_whose_metadata_counts_images_its_storage_lacks(tmp_path, scene_frames, capsys):
    """metadata.yaml says the image topic has messages, the .db3 has none of them (rows
    deleted, a file swapped): a one-line error naming the topic, not a StopIteration."""
    import sqlite3

    bag = tmp_path / "in"
    write_scene_bag(bag, scene_frames[:2], "sqlite3")
    with sqlite3.connect(bag / "in.db3") as db:
        db.execute("DELETE FROM messages WHERE topic_id = (SELECT id FROM topics WHERE "
                   "name = ?)", (IMAGE,))
    code, err = _cli(capsys, "replay", bag, "-o", tmp_path / "out", "--image-topic", IMAGE)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert f"image topic {IMAGE} has no readable messages (metadata.yaml counts 2)" in err
    assert not (tmp_path / "out").exists()


def test_missing_and_malformed_bags(tmp_path, capsys):
    code, err = _cli(capsys, "replay", tmp_path / "nope", "-o", tmp_path / "out")
    assert code == 2 and err.endswith("no such bag")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9}\n")
    code, err = _cli(capsys, "replay", bad, "-o", tmp_path / "out")
    assert code == 2 and "not a readable rosbag2 bag" in err and len(err.splitlines()) == 1
    code, err = _cli(capsys, "play", tmp_path / "nope")
    assert code == 2 and err.endswith("no such bag")


def test_topic_choice_errors(tmp_path, scene_frames):
    write_scene_bag(tmp_path / "in", scene_frames[:1])
    with bag_storage.open_bag(tmp_path / "in") as reader:
        types = bag_storage.topic_types(reader)
    with pytest.raises(bag_storage.BagError, match=r"several image topics.*/cam/depth.*/cam/image"):
        bag_replay.choose_topics(types)
    assert bag_replay.choose_topics(types, depth=DEPTH, labels=LABELS,
                              camera_info=INFO).image == IMAGE
    with pytest.raises(bag_storage.BagError, match="/cam/nope is not in the bag"):
        bag_replay.choose_topics(types, image="/cam/nope")
    with pytest.raises(bag_storage.BagError, match="is sensor_msgs/msg/CameraInfo, expected"):
        bag_replay.choose_topics(types, image=INFO)
    with pytest.raises(bag_storage.BagError, match="my_pkg/msg/Blob, expected"):
        bag_replay.choose_topics(types, image="/custom")
    with pytest.raises(bag_storage.BagError, match="needs both"):
        bag_replay.choose_topics(types, image=IMAGE, depth=DEPTH)


def test_unknown_types_and_empty_topics(tmp_path, pipeline):
    with pytest.raises(bag_storage.BagError, match="my_pkg/msg/Blob is unknown"):
        bag_storage.deserialize(b"\x00\x01\x00\x00", "my_pkg/msg/Blob", "/custom")
    with pytest.raises(bag_storage.BagError, match="could not be decoded"):
        bag_storage.deserialize(b"\x00\x01\x00\x00\x05", "sensor_msgs/msg/Image", "/cam/image")
    with pytest.raises(bag_storage.BagError, match="not installed"):
        bag_live.message_class("my_pkg/msg/Blob")
    with bag_storage.BagWriter(tmp_path / "empty") as writer:
        writer.connection(IMAGE, "sensor_msgs/msg/Image")
    with pytest.raises(bag_storage.BagError, match="has no messages"):
        bag_replay.replay(tmp_path / "empty", tmp_path / "out", pipeline, progress=False)
    with pytest.raises(bag_storage.BagError, match="exists already"):
        bag_storage.BagWriter(tmp_path / "empty")


def _load_script():
    spec = importlib.util.spec_from_file_location("make_demo_bag",
                                                  REPO / "bags" / "make_demo_bag.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["make_demo_bag"] = module
    spec.loader.exec_module(module)
    return module


def test_demo_bag_content_and_regeneration(tmp_path):
    """The committed bag holds 30 frames of 4 topics and is what the script makes: the first
    frames regenerated here are byte-identical (the full check: make_demo_bag.py --check)."""
    script = _load_script()
    committed = read_raw(script.BAG)
    assert {t: len(v) for t, v in committed.items()} == {
        script.COLOUR_TOPIC: 30, script.INFO_TOPIC: 30, script.DEPTH_TOPIC: 30,
        script.MASK_TOPIC: 30}
    size = sum(p.stat().st_size for p in script.BAG.rglob("*") if p.is_file())
    assert size < 4e6
    fresh = read_raw(script.write_demo_bag(tmp_path / "demo", count=2))
    for topic, items in fresh.items():
        assert items == committed[topic][:2], topic
    committed_parts = read_parts(script.BAG / "parts.json")   # every frame's, by stamp
    assert sorted(committed_parts) == sorted(
        script.START_S * 10 ** 9 + i * 200_000_000 for i in range(30))
    fresh_parts = read_parts(tmp_path / "demo" / "parts.json")
    assert fresh_parts == {stamp: committed_parts[stamp] for stamp in fresh_parts}
    assert len(fresh_parts) == 2 and all(fresh_parts.values())
    image = "sensor_msgs/msg/Image"
    mask = bag_storage.deserialize(committed[script.MASK_TOPIC][0][1], image, "m")
    depth = bag_storage.deserialize(committed[script.DEPTH_TOPIC][0][1], image, "d")
    assert (mask.encoding, depth.encoding) == ("mono8", "16UC1")
    assert 255 in mask.data


def read_raw(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list[tuple[int, bytes]]] = {}
    with bag_storage.open_bag(path) as reader:
        for conn, log_time, raw in bag_storage.messages(reader, path):
            out.setdefault(conn.topic, []).append((log_time, bytes(raw)))
    return out


# -- a writer killed outright: flushed messages survive, bag-reindex rebuilds the bag ----------
CHATTER = "/chatter"
KILLED_WRITER = """
import os, signal, sys
from affordance_ros.rosbag import storage as bag_storage

path, storage, flushed, total, size = sys.argv[1], sys.argv[2], *map(int, sys.argv[3:])
String = bag_storage.TYPESTORE.types["std_msgs/msg/String"]
writer = bag_storage.BagWriter(path, storage, incremental=True).open()
for i in range(total):
    writer.write_message("/chatter", "std_msgs/msg/String", i, String(data=f"{i} " + "x" * size))
    if i + 1 == flushed:
        writer.flush()
os.kill(os.getpid(), signal.SIGKILL)
"""


def _chatter(path: Path) -> list[int]:
    """The message numbers of a bag's (or a storage file's) /chatter topic, in order."""
    if path.is_file():
        return [int(bag_storage.deserialize(raw, "std_msgs/msg/String", CHATTER).data.split()[0])
                for _, _, raw in bag_reindex.salvage(path)[1]]
    return [int(m.data.split()[0]) for _, m in read_bag(path).get(CHATTER, [])]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_reindex_rebuilds_what_a_killed_writer_flushed(tmp_path, capsys, storage):
    """Killed with 3 MB written after its last flush: sqlite3 rolls that transaction back
    (its journal is hot), mcap keeps the chunks that filled and cuts off the pending one;
    every flushed message is in the rebuilt bag, and only whole ones."""
    bag = tmp_path / "killed"
    run = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(bag), storage, "30", "180",
                          "20000"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == -signal.SIGKILL, run.stderr
    names = sorted(p.name for p in bag.iterdir())
    assert "metadata.yaml" not in names
    if storage == "sqlite3":
        assert names == ["killed.db3", "killed.db3-journal"]
    with pytest.raises(bag_storage.BagError, match=re.escape(
            f"{bag}: an unfinished bag, killed.{'mcap' if storage == 'mcap' else 'db3'} "
            f"without metadata.yaml (a killed recorder leaves one); run affordance "
            f"bag-reindex {bag} to rebuild it")):
        read_bag(bag)
    code, err = _cli(capsys, "replay", bag, "-o", tmp_path / "out")
    assert code == 2 and "bag-reindex" in err and len(err.splitlines()) == 1
    assert cli.main(["bag-reindex", str(bag)]) == 0
    numbers = _chatter(bag)
    assert numbers == list(range(len(numbers)))
    assert len(numbers) == 30 if storage == "sqlite3" else 30 < len(numbers) < 180
    assert capsys.readouterr().out == f"{bag}: {CHATTER} {len(numbers)}\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["killed"]
    assert sorted(p.name for p in bag.iterdir()) == sorted(
        ["metadata.yaml", f"killed.{'mcap' if storage == 'mcap' else 'db3'}"])


def test_an_incremental_writer_keeps_what_it_wrote_when_it_fails(tmp_path):
    """A recording that fails (a later topic of an unknown type) keeps the messages it has;
    one that fails before any message leaves nothing to block a rerun."""
    String = bag_storage.TYPESTORE.types["std_msgs/msg/String"]
    for path, count in ((tmp_path / "some", 2), (tmp_path / "none", 0)):
        with pytest.raises(bag_storage.BagError, match="unknown"):
            with bag_storage.BagWriter(path, incremental=True) as writer:
                for i in range(count):
                    writer.write_message(CHATTER, "std_msgs/msg/String", i, String(data=f"{i}"))
                writer.connection("/custom", "my_pkg/msg/Blob")
    assert _chatter(tmp_path / "some") == [0, 1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["some"]


def test_salvage_reads_the_whole_messages_before_any_cut(tmp_path):
    """An MCAP file cut anywhere (a writer killed mid-write) gives the messages of its whole
    chunks, in order, never an error; the whole file gives them all, once."""
    bag = tmp_path / "bag"
    String = bag_storage.TYPESTORE.types["std_msgs/msg/String"]
    with bag_storage.BagWriter(bag) as writer:
        for i in range(40):
            writer.write_message(CHATTER, "std_msgs/msg/String", i, String(data=f"{i} x"))
            if i % 10 == 9:
                writer.flush()
    data = (bag / "bag.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    seen = set()
    for end in range(0, len(data), 7):
        cut.write_bytes(data[:end])
        numbers = _chatter(cut) if end >= 8 else []
        assert numbers == list(range(len(numbers))), end
        seen.add(len(numbers))
    assert seen == {0, 10, 20, 30, 40}
    assert _chatter(bag / "bag.mcap") == list(range(40))


def test_bag_reindex_keeps_topics_without_messages_and_rebuilds_a_whole_bag(tmp_path, capsys):
    bag = tmp_path / "bag"
    write_scene_bag(bag, list(scenes.sequence(1, n_scenes=1, frames_per_scene=2, width=32,
                                              height=24)), "sqlite3", compress=True)
    with bag_storage.BagWriter(tmp_path / "empty", "mcap") as writer:
        writer.connection(IMAGE, "sensor_msgs/msg/Image")
    before = read_raw(bag)
    (bag / "metadata.yaml").unlink()  # compressed messages are known by their zstd frames
    assert bag_reindex.reindex(bag) == {t: len(v) for t, v in before.items()}
    assert read_raw(bag) == before
    assert bag_reindex.reindex(tmp_path / "empty") == {IMAGE: 0}
    with bag_storage.open_bag(tmp_path / "empty") as reader:
        assert bag_storage.topic_types(reader) == {IMAGE: "sensor_msgs/msg/Image"}


def test_an_interrupted_bag_reindex_leaves_the_bag_as_it_was(tmp_path, monkeypatch):
    """Ctrl-C in the middle of a rebuild: the partial copy is dropped, never renamed over the
    bag it was rebuilt from (whose storage file would then be lost)."""
    bag = tmp_path / "bag"
    write_scene_bag(bag, list(scenes.sequence(1, n_scenes=1, frames_per_scene=3, width=32,
                                              height=24)), "mcap")
    messages = read_raw(bag)
    (bag / "metadata.yaml").unlink()   # as a killed recorder leaves it
    before = {p.name: p.read_bytes() for p in bag.iterdir()}
    salvage = bag_reindex.salvage

    def interrupted(path):
        connections, stream = salvage(path)

        def cut():
            yield next(stream)
            raise KeyboardInterrupt
        return connections, cut()

    monkeypatch.setattr(bag_reindex, "salvage", interrupted)
    with pytest.raises(KeyboardInterrupt):
        bag_reindex.reindex(bag)
    assert {p.name: p.read_bytes() for p in bag.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]   # no partial left
    monkeypatch.setattr(bag_reindex, "salvage", salvage)
    # The whole rebuild: every message back, the custom type's too (an MCAP file holds its
    # definition but not its hash, which is computed)
    assert bag_reindex.reindex(bag) == {t: len(v) for t, v in messages.items()}
    assert read_raw(bag) == messages and "/custom" in messages


def test_bag_reindex_errors_are_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "two").mkdir()
    for name in ("a.mcap", "b.db3"):
        (tmp_path / "two" / name).write_bytes(b"")
    (tmp_path / "garbage").mkdir()
    (tmp_path / "garbage" / "garbage.mcap").write_bytes(b"\x13\x37" * 100)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "junk.db3").write_bytes(b"\x13\x37" * 100)
    (tmp_path / "home").mkdir()
    for name in ("home.db3", "a.txt", "b.txt", "c.txt", "d.txt"):
        (tmp_path / "home" / name).write_text("keep")
    for bag, problem in [
            ("nope", "no such bag directory"),
            ("home", "not a bag directory (it holds a.txt, b.txt, c.txt and 1 more); only a bag is "
                     "rebuilt"),
            ("two", "expected one .mcap or .db3 file, found a.mcap, b.db3"),
            ("garbage", "garbage.mcap: not an MCAP file"),
            ("junk", "junk.db3: not a readable sqlite3 bag file (file is not a database)")]:
        code, err = _cli(capsys, "bag-reindex", tmp_path / bag)
        assert code == 2 and err.startswith("affordance bag-reindex: error: ") and \
            problem in err and len(err.splitlines()) == 1, err
    assert (tmp_path / "garbage" / "garbage.mcap").read_bytes() == b"\x13\x37" * 100
    assert len(list((tmp_path / "home").iterdir())) == 5


@pytest.mark.parametrize("command", ["play", "record", "bag-reindex"])
def test_bag_commands_describe_themselves(command, capsys):
    with pytest.raises(SystemExit):
        cli.main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert {"play": "Publish the messages of IN_BAG",
            "record": "Ctrl-C or SIGTERM (timeout, systemd, docker, launch) finishes the bag",
            "bag-reindex": "Rebuild BAG from its one .mcap or .db3 file"}[command] in text


@pytest.mark.parametrize("argv,problem", [
    (["record", "/x", "-o", "{out}", "--duration", "-1"],
     "duration must be a positive number of seconds, got -1.0"),
    (["record", "/x", "-o", "{out}", "--duration", "nan"],
     "duration must be a positive number of seconds, got nan"),
    (["record", "/x", "-o", "{out}", "--duration", "0"],
     "duration must be a positive number of seconds, got 0.0"),
    (["play", "{bag}", "--rate", "nan"], "rate must be a positive number, got nan"),
    (["play", "{bag}", "--delay", "-1"], "delay must be a number of seconds >= 0, got -1.0")])
def test_play_and_record_refuse_bad_numbers(tmp_path, scene_frames, capsys, argv, problem):
    pytest.importorskip("rclpy")
    write_scene_bag(tmp_path / "bag", scene_frames[:1])
    argv = [a.format(out=tmp_path / "out", bag=tmp_path / "bag") for a in argv]
    code, err = _cli(capsys, *argv)
    assert (code, err) == (2, f"affordance {argv[0]}: error: {problem}")
    assert not (tmp_path / "out").exists()


def test_replay_scores_each_frames_best_grasp_against_the_parts(tmp_path, scene_frames, capsys,
                                                               tiny_dinov2_dir):
    """A bag with parts.json beside it: replay --json reports grasps.{top1_on_part, axis_ok,
    width_ok, approach_ok, n_frames}, each frame's the checks of the grasp the frame path
    gives; without depth nothing is scored; a bad parts file fails before the model loads."""
    from affordance_ros.core.backbone import Backbone
    from affordance_ros.learn.parts import write_parts

    write_scene_bag(tmp_path / "in", scene_frames)
    rods = [scenes.graspable_rods(frame) for frame in scene_frames]
    write_parts(tmp_path / "in" / "parts.json", "camera",
                [(START_NS + i * 200_000_000, r) for i, r in enumerate(rods[:2])])
    model = ["--backbone", str(tiny_dinov2_dir), "--dtype", "float32", "--mode", "full",
             "--input-size", "224"]
    code = cli.main(["replay", str(tmp_path / "in"), "-o", str(tmp_path / "out"),
                     "--image-topic", IMAGE, "--depth-topic", DEPTH, "--camera-info-topic",
                     INFO, "--json", str(tmp_path / "r.json"), "--report",
                     str(tmp_path / "r.md"), *model])
    out = capsys.readouterr().out
    assert code == 0
    assert f"grasps against {tmp_path / 'in' / 'parts.json'}: top1_on_part=" in out
    report = json.loads((tmp_path / "r.json").read_text())
    assert set(report["grasps"]) == {*metrics.GRASP_METRICS, "n_frames", "collision_free"}
    assert report["grasps"]["n_frames"] == 2          # the third frame has no parts entry
    assert report["per_frame"][2]["grasp"] == {}
    assert "## Grasps against the part geometry" in (tmp_path / "r.md").read_text()
    defaults = load_defaults()   # the replay's picks: its top-K and separation
    pipeline = Pipeline(Backbone(str(tiny_dinov2_dir), "cpu", "float32", "full", 224),
                        None, PipelineSettings.from_settings(defaults))
    free = total = 0
    for i, frame in enumerate(scene_frames):
        depth = frame.depth_mm.astype(np.float32) / 1000
        depth[frame.depth_mm == 0] = np.nan
        found = pipeline.process(frame.rgb, depth, Intrinsics.from_k(frame.camera.k))
        # the replay checks each grasp against the depth as the node does: the first grasp
        # on ~/grasps is the one scored
        assert (report["per_frame"][i]["grasps_3d"], report["per_frame"][i]["grasps_free"]) \
            == (sum(g.has_3d for g in found.grasps), sum(g.collision_free for g in found.grasps))
        total += report["per_frame"][i]["grasps_3d"]
        free += report["per_frame"][i]["grasps_free"]
        if i < 2:
            planned = planner_grasps(found.grasps)
            expected = metrics.top_grasp_checks(planned[0] if planned else None, rods[i],
                                                pipeline.settings.gripper.max_width)
            assert report["per_frame"][i]["grasp"] == metrics.json_ready(expected)
    assert total and report["grasps"]["collision_free"] == pytest.approx(free / total)
    assert "3D grasps free of the depth" in (tmp_path / "r.md").read_text()

    code = cli.main(["replay", str(tmp_path / "in"), "-o", str(tmp_path / "out2"),
                     "--image-topic", IMAGE, "--json", str(tmp_path / "r2.json"), *model])
    captured = capsys.readouterr()
    assert code == 0 and "without --depth-topic the grasps are 2D" in captured.err
    assert json.loads((tmp_path / "r2.json").read_text())["grasps"] is None

    (tmp_path / "bad.json").write_text('{"format": "affordance-parts/1", "frames": [{}]}')
    code = cli.main(["replay", str(tmp_path / "in"), "-o", str(tmp_path / "out3"),
                     "--image-topic", IMAGE, "--parts", str(tmp_path / "bad.json"), *model])
    assert code == 2 and not (tmp_path / "out3").exists()
    assert capsys.readouterr().err == (f"affordance replay: error: {tmp_path / 'bad.json'}: "
                                       "frames[0]: expected a stamp (sec, nanosec) and parts\n")


def test_a_best_grasp_without_3d_counts_as_off_the_part():
    rod = metrics.Rod((0.0, 0.0, 0.5), (0.1, 0.0, 0.5), 0.01)
    checks = metrics.top_grasp_checks(None, [rod], 0.08)
    assert checks["top1_on_part"] == 0.0 and np.isnan(checks["axis_ok"])


@pytest.mark.parametrize(("engine", "dtype"), (("torch", "float32"), ("onnxruntime", "float32"),
                                               ("onnxruntime", "int8"), ("auto", "auto")))
def test_cli_replay_runs_on_every_engine(tmp_path, scene_frames, capsys, tiny_dinov2_dir,
                                         engine, dtype):
    """The replay publishes what a pipeline on the same engine computes; int8 really runs."""
    from affordance_ros.core.backbone import Backbone

    write_scene_bag(tmp_path / "in", scene_frames[:2])
    code = cli.main(["replay", str(tmp_path / "in"), "-o", str(tmp_path / "out"),
                     "--image-topic", IMAGE, "--report", str(tmp_path / "r.md"),
                     "--backbone", str(tiny_dinov2_dir), "--engine", engine, "--dtype", dtype,
                     "--mode", "full", "--input-size", "224"])
    assert code == 0, capsys.readouterr().err
    backbone = Backbone(str(tiny_dinov2_dir), "cpu", dtype, "full", 224, engine=engine)
    assert backbone.describe() in (tmp_path / "r.md").read_text()
    pipeline, torch_pipeline = Pipeline(backbone), Pipeline(
        Backbone(str(tiny_dinov2_dir), "cpu", "float32", "full", 224, engine="torch"))
    heatmaps = read_bag(tmp_path / "out")["/affordance/heatmap"]
    for frame, (_, msg) in zip(scene_frames[:2], heatmaps, strict=True):
        values = np.frombuffer(msg.data.tobytes(), "<f4").reshape(96, 128)
        np.testing.assert_allclose(values, pipeline.process(frame.rgb).heatmap, atol=1e-6)
        on_torch = torch_pipeline.process(frame.rgb).heatmap
        if backbone.dtype_name == "int8":
            assert not np.allclose(values, on_torch, atol=1e-4)
        np.testing.assert_allclose(values, on_torch, atol=0.05)


@pytest.mark.parametrize("kind", ["linear", "mlp", "neighbour", "context", "depth",
                                  "neighbour_depth"])
def test_replay_runs_every_head_kind_and_a_depth_head_lists_a_frame_without_depth(
        tmp_path, scene_frames, tiny_backbone, kind):
    """Each kind's heatmaps in the replayed bag are the pipeline's on the same colour and
    depth; frame 1's depth is all holes: an RGB head scores it, a depth head lists it as
    rejected with the reason and writes nothing for it."""
    from depth_heads import depth_heads

    from affordance_ros.core.geometry import Intrinsics
    from affordance_ros.core.head import Head, HeadFile, HeadInfo, ScoringHead

    heads = depth_heads(tiny_backbone.spec, tiny_backbone.feature_dim,
                        (("graspable", kind),)) if kind != "mlp" else HeadFile([Head(
                            ScoringHead(tiny_backbone.feature_dim, "mlp", 8).eval(),
                            HeadInfo(backbone=tiny_backbone.spec, kind="mlp", hidden=8,
                                     feature_dim=tiny_backbone.feature_dim, mode="full",
                                     input_size=224))])
    pipeline = Pipeline(tiny_backbone, heads, PipelineSettings.from_settings(
        {"top_k": 5, "min_separation": 10.0}))
    holes = np.zeros_like(scene_frames[1].depth_mm)
    write_scene_bag(tmp_path / "in", scene_frames, replace={(DEPTH, 1): scalar_to_fields(holes)})
    result = _replay(tmp_path / "in", tmp_path / "out", pipeline)
    scored = [0, 2] if "depth" in kind else [0, 1, 2]
    assert [f"stamp {f.stamp:.3f}" for f in result.frames] == [_stamp(i) for i in scored]
    if "depth" in kind:
        assert len(result.rejected) == 1, result.rejected
        assert result.rejected[0].startswith(f"{IMAGE} {_stamp(1)}: ")
        assert "has a depth head: depth covers 0% of the frame" in result.rejected[0]
    else:
        assert not result.rejected
    heats = read_bag(tmp_path / "out")["/affordance/heatmap"]
    assert len(heats) == len(scored)
    for (_, heat), i in zip(heats, scored, strict=True):
        frame = scene_frames[i]
        depth = None if i == 1 else frame.depth_mm.astype(np.float32) / 1000.0
        expected = pipeline.process(frame.rgb, depth, Intrinsics.from_k(frame.camera.k))
        values = np.frombuffer(heat.data.tobytes(), "<f4").reshape(96, 128)
        np.testing.assert_allclose(values, expected.heatmap, atol=1e-6)
