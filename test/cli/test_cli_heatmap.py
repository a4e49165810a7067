"""Tests for ``affordance heatmap``: PNGs for real images; bad input is one line and exit 2."""

from __future__ import annotations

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
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_heatmaps_for_two_real_images(two_umd_images, tmp_path, capsys):
    out_dir = tmp_path / "out"
    assert main(["heatmap", *map(str, two_umd_images), "-o", str(out_dir), *FAST]) == 0
    stdout = capsys.readouterr().out
    assert "embedded (D=384" in stdout and "dino-norm baseline" in stdout
    for image in two_umd_images:
        png = out_dir / f"{image.stem}_heatmap.png"
        assert f"{image} -> {png}" in stdout
        panel = read_rgb(png)
        assert panel.shape[0] == 320 + 24
        assert panel.shape[1] == 2 * 320 + 4    # two square tiles and a gap
        assert panel.std() > 10                           # an image, not a blank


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
    ("--min-separation", "-5", "--min-separation: -5.0 is outside 0 .. 1000")])
def test_pipeline_options_outside_the_node_ranges(tmp_path, capsys, option, value, message):
    """The node's parameter ranges hold for the CLI's options too: one line and exit 2."""
    image = write_png(tmp_path / "flat.png", np.full((32, 48, 3), 128, np.uint8))
    assert main(["heatmap", str(image), "-o", str(tmp_path / "out"), option, value,
                 *FAST]) == 2
    assert error_line(capsys) == f"affordance heatmap: error: {message}"
    assert not (tmp_path / "out").exists()
