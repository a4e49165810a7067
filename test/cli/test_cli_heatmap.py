"""Tests for ``affordance heatmap``: PNGs for real images; bad input is one line and exit 2."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from affordance_ros.cli import main
from affordance_ros.core.head import Head, HeadInfo, ScoringHead, save_head
from affordance_ros.core.images import read_rgb, write_png

FAST = ["--device", "cpu", "--dtype", "float32"]


@pytest.fixture(scope="module")
def two_umd_images(umd_dir):
    paths = [sorted(umd_dir.glob(f"{name}/*_rgb.jpg"))[0] for name in ("hammer_01", "mug_01")]
    assert all(p.is_file() for p in paths)
    return paths


def write_head(path, backbone: str, dim: int, mode: str = "crop", input_size: int = 448):
    torch.manual_seed(0)
    info = HeadInfo(backbone=backbone, feature_dim=dim, mode=mode, input_size=input_size)
    return save_head(Head(ScoringHead(dim).eval(), info), path)


def error_line(capsys) -> str:
    return error_line_of(capsys.readouterr().err)


def error_line_of(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_heatmaps_for_two_real_images(two_umd_images, tmp_path, capsys):
    out_dir = tmp_path / "out"
    argv = ["heatmap", *map(str, two_umd_images), "-o", str(out_dir), "--head", "baseline"]
    assert main([*argv, *FAST]) == 0
    stdout = capsys.readouterr().out
    assert "embedded (D=384" in stdout and "dino-norm baseline" in stdout
    for image in two_umd_images:
        png = out_dir / f"{image.stem}_heatmap.png"
        assert f"{image} -> {png}" in stdout
        panel = read_rgb(png)
        assert panel.shape[0] == 320 + 24
        assert panel.shape[1] == 2 * 320 + 4    # two square tiles and a gap
        assert panel.std() > 10                           # an image, not a blank


def test_without_a_head_the_shipped_one_scores(tmp_path, capsys):
    """A fresh install's `affordance heatmap photo.jpg --json out.json`: the shipped head,
    named in the output and the JSON, beside the baseline."""
    from affordance_ros.core.default_head import SHIPPED_HEAD

    photo = write_png(tmp_path / "photo.png", np.full((96, 128, 3), 90, np.uint8))
    report = tmp_path / "out.json"
    assert main(["heatmap", str(photo), "-o", str(tmp_path), "--json", str(report),
                 *FAST]) == 0
    captured = capsys.readouterr()
    assert f"scorer: shipped head {SHIPPED_HEAD}" in captured.out and captured.err == ""
    assert json.loads(report.read_text())["scorer"] == f"shipped head {SHIPPED_HEAD}"
    assert read_rgb(tmp_path / "photo_heatmap.png").shape[1] == 3 * round(128 * 320 / 96) + 8


def test_a_backbone_the_shipped_head_does_not_fit_warns_once(tiny_dinov2_dir, tmp_path,
                                                              capsys):
    photo = write_png(tmp_path / "photo.png", np.full((96, 128, 3), 90, np.uint8))
    assert main(["heatmap", str(photo), "-o", str(tmp_path), "--backbone",
                 str(tiny_dinov2_dir), *FAST]) == 0
    captured = capsys.readouterr()
    assert "scorer: dino-norm baseline" in captured.out
    line = error_line_of(captured.err)
    assert f"the shipped head was trained on backbone 'embedded' (384-d), which is not " \
        f"'{tiny_dinov2_dir}'" in line and "affordance train DATA_DIR --backbone" in line


def test_heatmap_with_a_head_adds_a_panel(two_umd_images, tmp_path, capsys):
    head = write_head(tmp_path / "head.safetensors", "embedded", 384, mode="full",
                      input_size=224)
    out_dir = tmp_path / "out"
    argv = ["heatmap", str(two_umd_images[0]), "--head", str(head), "-o", str(out_dir), *FAST]
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert f"scorer: {head}" in captured.out and captured.err == ""
    panel = read_rgb(out_dir / f"{two_umd_images[0].stem}_heatmap.png")
    assert panel.shape == (344, 3 * 320 + 2 * 4, 3)


def test_non_image_file(tmp_path, capsys):
    fake = tmp_path / "notes.jpg"
    fake.write_text("not an image\n")
    assert main(["heatmap", str(fake), "-o", str(tmp_path), *FAST]) == 2
    line = error_line(capsys)
    assert line.startswith("affordance heatmap: error:") and f"{fake}: not a readable image" in line
    assert not list(tmp_path.glob("*.png"))


def test_empty_file(tmp_path, capsys):
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    assert main(["heatmap", str(empty), "-o", str(tmp_path), *FAST]) == 2
    assert "not a readable image" in error_line(capsys)


def test_missing_file(two_umd_images, tmp_path, capsys):
    missing = tmp_path / "absent.png"
    argv = ["heatmap", str(two_umd_images[0]), str(missing), "-o", str(tmp_path), *FAST]
    assert main(argv) == 2
    assert f"{missing}: no such file" in error_line(capsys)
    assert not list(tmp_path.glob("*.png"))   # nothing written before the bad file is found


def test_head_feature_dim_mismatch(two_umd_images, tiny_dinov2_dir, tmp_path, capsys):
    head = write_head(tmp_path / "head.safetensors", "embedded", 384)  # also another mode
    argv = ["heatmap", str(two_umd_images[0]), "--backbone", str(tiny_dinov2_dir),
            "--head", str(head), "-o", str(tmp_path), *FAST]
    assert main(argv) == 2
    line = error_line(capsys)
    assert "feature dim 384" in line and "gives 32" in line and str(tiny_dinov2_dir) in line


def test_head_backbone_mismatch_with_embedded(two_umd_images, tmp_path, capsys):
    head = write_head(tmp_path / "head.safetensors", "facebook/dinov2-small", 384)
    argv = ["heatmap", str(two_umd_images[0]), "--head", str(head), "-o", str(tmp_path), *FAST]
    assert main(argv) == 2
    line = error_line(capsys)
    assert "'facebook/dinov2-small'" in line and "'embedded'" in line


def test_unreadable_head(two_umd_images, tiny_dinov2_dir, tmp_path, capsys):
    head = tmp_path / "head.safetensors"
    head.write_bytes(np.arange(100, dtype=np.uint8).tobytes())
    argv = ["heatmap", str(two_umd_images[0]), "--backbone", str(tiny_dinov2_dir),
            "--head", str(head), "-o", str(tmp_path), *FAST]
    assert main(argv) == 2
    assert "not a safetensors head file" in error_line(capsys)


def test_bad_input_size(two_umd_images, tiny_dinov2_dir, tmp_path, capsys):
    argv = ["heatmap", str(two_umd_images[0]), "--backbone", str(tiny_dinov2_dir),
            "--input-size", "230", "-o", str(tmp_path), *FAST]
    assert main(argv) == 2
    assert "multiple of 14" in error_line(capsys)


def test_unwritable_output_dir(tmp_path, capsys):
    """An OSError writing -o DIR (here DIR is under a file) is one line and exit 2."""
    image = write_png(tmp_path / "flat.png", np.full((32, 48, 3), 128, np.uint8))
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["heatmap", str(image), "-o", str(blocker / "out"), *FAST]) == 2
    line = error_line(capsys)
    assert line.startswith("affordance heatmap: error:") and str(blocker) in line


@pytest.mark.parametrize("option,value,message", [
    ("--top-k", "0", "--top-k: 0 is outside 1 .. 100"),
    ("--top-k", "-3", "--top-k: -3 is outside 1 .. 100"),
    ("--min-separation", "-5", "--min-separation: -5.0 is outside 0 .. 1000"),
    ("--refine-radius", "-1", "--refine-radius: -1.0 is outside 0 .. 8"),
    ("--gripper-max-width", "0", "--gripper-max-width: 0.0 is outside 0.005 .. 1"),
    ("--grasp-margin", "0.5", "--grasp-margin: 0.5 is outside 0 .. 0.1"),
    ("--depth-min", "-0.1", "--depth-min: -0.1 is outside 0 .. 1"),
    ("--depth-max", "500", "--depth-max: 500.0 is outside 1 .. 100")])
def test_pipeline_options_outside_the_node_ranges(tmp_path, capsys, option, value, message):
    """The node's parameter ranges hold for the CLI's options too: one line and exit 2."""
    image = write_png(tmp_path / "flat.png", np.full((32, 48, 3), 128, np.uint8))
    assert main(["heatmap", str(image), "-o", str(tmp_path / "out"), option, value,
                 *FAST]) == 2
    assert error_line(capsys) == f"affordance heatmap: error: {message}"
    assert not (tmp_path / "out").exists()


def png_declaring(width: int, height: int) -> bytes:
    """A few hundred bytes of PNG whose IHDR declares width x height RGB pixels."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    return (b"\x89PNG\r\n\x1a\n"
            + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 100)) + chunk(b"IEND", b""))


def test_png_header_beyond_max_pixels_is_refused_before_decoding(tmp_path, capsys):
    """A tiny file whose header declares 60000x60000: refused from its header (was a
    cv2.error traceback from imdecode)."""
    big = tmp_path / "big.png"
    big.write_bytes(png_declaring(60000, 60000))
    assert main(["heatmap", str(big), "-o", str(tmp_path / "out"), *FAST]) == 2
    assert error_line(capsys) == (f"affordance heatmap: error: {big}: 60000x60000 = "
                                  "3600000000 pixels exceeds max_pixels=16777216")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("suffix", [".jpg", ".png", ".bmp"])
def test_max_pixels_option(tmp_path, capsys, suffix):
    """--max-pixels (default from the config) holds for PNG and JPEG headers and, once
    decoded, for formats without a header reader."""
    image = tmp_path / f"small{suffix}"
    assert cv2.imwrite(str(image), np.full((32, 48, 3), 128, np.uint8))
    argv = ["heatmap", str(image), "-o", str(tmp_path / "out"), "--max-pixels", "1535", *FAST]
    assert main(argv) == 2
    assert error_line(capsys) == (f"affordance heatmap: error: {image}: 48x32 = 1536 pixels "
                                  "exceeds max_pixels=1535")
    assert main([*argv[:-len(FAST) - 1], "0", *FAST]) == 2
    assert error_line(capsys).startswith("affordance heatmap: error: --max-pixels: 0 is outside")


def test_opencv_size_limit_is_one_line(tmp_path, capsys):
    """A BMP declaring 60000x60000 (no header reader here): OpenCV's own limit, one line."""
    _, encoded = cv2.imencode(".bmp", np.zeros((4, 4, 3), np.uint8))
    data = bytearray(encoded.tobytes())
    data[18:26] = struct.pack("<ii", 60000, 60000)
    big = tmp_path / "big.bmp"
    big.write_bytes(bytes(data))
    assert main(["heatmap", str(big), "-o", str(tmp_path), *FAST]) == 2
    line = error_line(capsys)
    assert line.startswith(f"affordance heatmap: error: {big}: not a readable image (OpenCV")


def test_a_directory_as_image_or_head_is_named_a_directory(tmp_path, capsys):
    image = write_png(tmp_path / "flat.png", np.full((32, 48, 3), 128, np.uint8))
    assert main(["heatmap", str(tmp_path), "-o", str(tmp_path / "out"), *FAST]) == 2
    assert error_line(capsys).endswith(f"{tmp_path}: is a directory, not an image file")
    argv = ["heatmap", str(image), "--head", str(tmp_path), "-o", str(tmp_path / "out"), *FAST]
    assert main(argv) == 2
    assert error_line(capsys).endswith(f"{tmp_path}: is a directory, not a head file")


def test_images_with_one_name_get_one_panel_each(tiny_dinov2_dir, tmp_path, capsys):
    """a/x.png, b/x.png and x_2.png: three panels, none overwritten, the renaming said."""
    inputs = []
    for value, where in zip((40, 120, 200), ("a/x.png", "b/x.png", "x_2.png"), strict=True):
        inputs.append(write_png(tmp_path / "in" / where, np.full((32, 48, 3), value, np.uint8)))
    out = tmp_path / "dup"
    argv = ["heatmap", *map(str, inputs), "--backbone", str(tiny_dinov2_dir), "-o", str(out),
            "--head", "baseline", *FAST]
    assert main(argv) == 0
    captured = capsys.readouterr()
    names = ["x_heatmap.png", "x_3_heatmap.png", "x_2_heatmap.png"]
    assert sorted(p.name for p in out.iterdir()) == sorted(names)
    for image, name, value in zip(inputs, names, (40, 120, 200), strict=True):
        assert f"{image} -> {out / name}" in captured.out
        assert tuple(read_rgb(out / name)[100, 100]) == (value,) * 3   # the RGB tile's pixel
    assert captured.err == (f"affordance: warning: {inputs[1]}: an earlier IMAGE has the "
                            "name x too; writing x_3_heatmap.png\n")


def test_heatmap_panels_show_the_tasks_asked_for_side_by_side(tiny_dinov2_dir, tmp_path,
                                                              capsys):
    from affordance_ros.core.head import add_task

    head = tmp_path / "tasks.safetensors"
    for seed, task in enumerate(("graspable", "cut", "scoop")):
        torch.manual_seed(seed)
        add_task(head, Head(ScoringHead(32).eval(), HeadInfo(str(tiny_dinov2_dir), 32,
                                                             mode="full", task=task)))
    image = write_png(tmp_path / "a.png", np.random.default_rng(0).integers(
        0, 255, (64, 64, 3), dtype=np.uint8))
    base = ["heatmap", str(image), "--head", str(head), "--backbone", str(tiny_dinov2_dir),
            "--mode", "full", "--input-size", "224", *FAST]
    tile = 320 + 4
    assert main([*base, "-o", str(tmp_path / "all")]) == 0
    assert "(tasks graspable, cut, scoop)" in capsys.readouterr().out
    assert read_rgb(tmp_path / "all" / "a_heatmap.png").shape[1] == 5 * tile - 4
    assert main([*base, "-o", str(tmp_path / "two"), "--task", "scoop", "--task", "cut"]) == 0
    assert "(tasks scoop, cut)" in capsys.readouterr().out
    two = read_rgb(tmp_path / "two" / "a_heatmap.png")
    assert two.shape[1] == 3 * tile - 4
    assert main([*base, "-o", str(tmp_path / "x"), "--task", "pound"]) == 2
    assert error_line(capsys) == (f"affordance heatmap: error: {head}: no task 'pound' (its "
                                  "tasks: graspable, cut, scoop)")
    assert main(["heatmap", str(image), "--task", "cut", "--head", "baseline", "-o",
                 str(tmp_path / "y")]) == 2
    assert error_line(capsys).endswith("--task: needs a head file of the task, not the "
                                       "baseline")
    assert main(["heatmap", str(image), "--task", "cut", "-o", str(tmp_path / "y")]) == 2
    assert error_line(capsys).endswith("no task 'cut' (its tasks: graspable)")  # shipped


def test_json_and_npy_hold_each_images_picks_grasps_and_heatmap(tiny_dinov2_dir, tmp_path,
                                                                 capsys):
    """--json: per image the picks and 2D grasps the pipeline gives (and the panel shows),
    --npy: the heatmap they were picked from; machine-readable without ROS."""
    from affordance_ros.config import load_defaults
    from affordance_ros.core.pipeline import Pipeline, PipelineSettings
    from affordance_ros.synthetic import scenes

    frame = next(scenes.sequence(4, n_scenes=1, frames_per_scene=1, width=160, height=120))
    image = write_png(tmp_path / "in" / "scene.png", frame.rgb)
    report, npy = tmp_path / "r" / "grasps.json", tmp_path / "npy"
    argv = ["heatmap", str(image), str(image), "--backbone", str(tiny_dinov2_dir), "-o",
            str(tmp_path / "out"), "--json", str(report), "--npy", str(npy), "--top-k", "3",
            "--refine-radius", "1", *FAST]
    assert main(argv) == 0
    assert f"picks and grasps -> {report}" in capsys.readouterr().out
    data = json.loads(report.read_text())
    assert data["settings"]["refine_radius"] == 1.0 and data["settings"]["top_k"] == 3
    assert "radians from +u towards +v" in data["fields"]
    assert [Path(row["heatmap_npy"]).name for row in data["images"]] == \
        ["scene_heatmap.npy", "scene_2_heatmap.npy"]
    from affordance_ros.core.backbone import Backbone

    backbone = Backbone(str(tiny_dinov2_dir), "cpu", "float32", "full", 224)
    defaults = load_defaults()
    expected = Pipeline(backbone, None, PipelineSettings.from_settings(
        dict(defaults, top_k=3, refine_radius=1.0))).process(read_rgb(image))
    for row in data["images"]:
        assert (row["width"], row["height"]) == (160, 120)
        heat = np.load(row["heatmap_npy"])
        assert heat.dtype == np.float32 and heat.shape == (120, 160)
        np.testing.assert_allclose(heat, expected.heatmap, atol=1e-6)
        assert [(p["u"], p["v"]) for p in row["picks"]] == \
            [(p.u, p.v) for p in expected.picks]
        assert row["grasps"] == [g.to_dict() for g in expected.grasps]   # JSON floats round-trip
        assert len(row["grasps"]) == 3 and "position" not in row["grasps"][0]  # no depth


def test_json_and_npy_destinations_are_checked_before_any_work(tmp_path, capsys):
    image = write_png(tmp_path / "flat.png", np.full((32, 48, 3), 128, np.uint8))
    (tmp_path / "taken").mkdir()
    assert main(["heatmap", str(image), "-o", str(tmp_path / "out"), "--json",
                 str(tmp_path / "taken"), *FAST]) == 2
    assert error_line(capsys) == f"affordance heatmap: error: --json {tmp_path / 'taken'}: " \
                                 "is a directory"
    (tmp_path / "file").write_text("")
    assert main(["heatmap", str(image), "-o", str(tmp_path / "out"), "--npy",
                 str(tmp_path / "file" / "npy"), *FAST]) == 2
    assert "--npy" in error_line(capsys)
    assert not (tmp_path / "out").exists()


def test_json_holds_each_tasks_picks_and_grasps(tiny_dinov2_dir, tmp_path):
    """A head file of several tasks: --json has each task's picks and grasps (what the
    node publishes on ~/<task>/top_k), in the order asked for; the first task's are the
    image's own."""
    from dataclasses import asdict

    from affordance_ros.config import load_defaults
    from affordance_ros.core.head import add_task, load_heads
    from affordance_ros.core.pipeline import Pipeline, PipelineSettings

    head = tmp_path / "tasks.safetensors"
    for seed, task in enumerate(("graspable", "cut", "scoop")):
        torch.manual_seed(seed)
        add_task(head, Head(ScoringHead(32).eval(), HeadInfo(str(tiny_dinov2_dir), 32,
                                                             mode="full", task=task)))
    rgb = np.random.default_rng(1).integers(0, 255, (64, 80, 3), dtype=np.uint8)
    image = write_png(tmp_path / "a.png", rgb)
    report = tmp_path / "r.json"
    assert main(["heatmap", str(image), "--head", str(head), "--backbone",
                 str(tiny_dinov2_dir), "--mode", "full", "--input-size", "224", "--task",
                 "scoop", "--task", "cut", "-o", str(tmp_path / "out"), "--json", str(report),
                 *FAST]) == 0
    [row] = json.loads(report.read_text())["images"]
    assert list(row["tasks"]) == ["scoop", "cut"]
    assert row["tasks"]["scoop"] == {"picks": row["picks"], "grasps": row["grasps"]}
    from affordance_ros.core.backbone import Backbone

    backbone = Backbone(str(tiny_dinov2_dir), "cpu", "float32", "full", 224)
    defaults = load_defaults()
    cut = Pipeline(backbone, load_heads(head).select(["cut"]),
                   PipelineSettings.from_settings(defaults)).process(read_rgb(image))
    assert row["tasks"]["cut"]["picks"] == [asdict(p) for p in cut.picks]
    assert row["tasks"]["cut"]["picks"] != row["picks"]


def test_an_extreme_aspect_ratio_is_scored_and_its_panel_bounded(tiny_dinov2_dir,
                                                                 tiny_backbone, tmp_path,
                                                                 capsys, monkeypatch):
    """A 5000x4 PNG beside ordinary images, with a head (three tiles): its panel is bounded
    (was: 400 000-pixel-wide tiles the PNG encoder refused, exit 2, later images never
    scored, no --json); and an image that does fail still leaves the JSON of those done."""
    from affordance_ros.core import images

    head = write_head(tmp_path / "head.safetensors", tiny_backbone.spec,
                      tiny_backbone.feature_dim, mode="full", input_size=224)
    rng = np.random.default_rng(0)
    paths = [write_png(tmp_path / "in" / f"{name}.png",
                       rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
             for name, (h, w) in (("a", (48, 64)), ("wide", (4, 5000)), ("tall", (5000, 4)),
                                  ("b", (48, 64)))]
    report = tmp_path / "grasps.json"
    argv = ["heatmap", *map(str, paths), "--backbone", str(tiny_dinov2_dir), "--head",
            str(head), "-o", str(tmp_path / "out"), "--json", str(report), *FAST]
    assert main(argv) == 0, capsys.readouterr().err
    rows = json.loads(report.read_text())["images"]
    assert [Path(r["image"]).stem for r in rows] == ["a", "wide", "tall", "b"]
    for row in rows:
        panel = read_rgb(row["panel"])
        assert panel.shape[0] == 320 + 24 and panel.shape[1] <= 3 * 4 * 320 + 8, panel.shape
    written = images.write_png

    def failing(path, rgb):
        if "tall" in str(path):
            raise images.ImageFileError(f"{path}: PNG encoding failed")
        return written(path, rgb)

    monkeypatch.setattr(images, "write_png", failing)
    report.unlink()
    assert main(argv) == 2
    assert [Path(r["image"]).stem for r in json.loads(report.read_text())["images"]] == \
        ["a", "wide"]


def test_a_depth_head_scores_each_image_with_its_depth_and_refuses_one_without(
        tiny_dinov2_dir, tiny_backbone, tmp_path, capsys):
    from depth_heads import metres, scene_frame, write_depth_heads

    from affordance_ros.core.head import load_heads
    from affordance_ros.core.pipeline import Pipeline

    scene = scene_frame()
    image = write_png(tmp_path / "in" / "scene.png", scene.rgb)
    depth = tmp_path / "in" / "scene_depth.png"
    assert cv2.imwrite(str(depth), scene.depth_mm)
    head = write_depth_heads(tmp_path / "depth.safetensors", str(tiny_dinov2_dir),
                             tiny_backbone.feature_dim, (("graspable", "depth"),
                                                         ("cut", "neighbour_depth")))
    base = ["heatmap", str(image), "--head", head, "--backbone", str(tiny_dinov2_dir),
            "--mode", "full", "--input-size", "224", "-o", str(tmp_path / "out"), *FAST]
    npy, report = tmp_path / "npy", tmp_path / "r.json"
    assert main([*base, "--depth", str(depth), "--npy", str(npy), "--json", str(report)]) == 0
    capsys.readouterr()
    expected = Pipeline(tiny_backbone, load_heads(head)).process(scene.rgb,
                                                                 metres(scene.depth_mm))
    np.testing.assert_allclose(np.load(npy / "scene_heatmap.npy"), expected.heatmap,
                               atol=1e-6)
    assert set(json.loads(report.read_text())["images"][0]["tasks"]) == {"graspable", "cut"}
    assert main(base) == 2
    line = error_line(capsys)
    assert "has a depth head: the frame has no depth, so the frame is not scored" in line
    assert main([*base, "--depth", str(depth), "--depth", str(depth)]) == 2
    assert "--depth: given 2 times for 1 image(s)" in error_line(capsys)
