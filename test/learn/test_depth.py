"""Tests for affordance_ros.learn.depth: a data directory's depth for depth heads, and a
depth head trained, evaluated and cross-validated from it."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from annotation_data import graspable_block, image_names, make_data_dir

from affordance_ros.cli import main
from affordance_ros.core.backbone import Features
from affordance_ros.core.depth_inputs import DEPTH_NAMES, DEPTH_WIDTH, patch_depth
from affordance_ros.core.encodings import depth_to_metres, scalar_to_fields
from affordance_ros.core.geometry import plan_geometry
from affordance_ros.core.head import load_head
from affordance_ros.learn.depth import (
    DepthFileError,
    data_depth_features,
    depth_file,
    read_depth_m,
)

SIZE = 112


def block_depth_mm(k: int) -> np.ndarray:
    """A table sloping along the rows (0.70-0.76 m; linear in depth, so a plane only
    nearly: its 1/z is not quite affine) with image k's graspable block standing
    4 cm out of it, in millimetres."""
    rows = np.linspace(700, 760, SIZE)[:, None] * np.ones((1, SIZE))
    block = np.kron(graspable_block(k), np.ones((SIZE // 16, SIZE // 16), int)).astype(bool)
    return np.where(block, rows - 40, rows).astype(np.uint16)


def depth_data(root, n_objects: int = 6, without: int = 1):
    """:func:`annotation_data.make_data_dir` (one view each, regions as the blocks) with
    depth/<stem>.png of :func:`block_depth_mm`, but for the last ``without`` images."""
    from affordance_ros.core.images import write_png

    objects = {f"{('mug', 'knife')[k % 2]}_{k:02d}": "train" for k in range(n_objects)}
    data = make_data_dir(root, objects, size=SIZE, views=1)
    images = image_names(objects, views=1)
    for k, image in enumerate(images):
        cells = np.kron(graspable_block(k), np.ones((7, 7), int))
        write_png(data.region_file(image), cells.astype(np.uint8) * 255)
        if k < len(images) - without:
            path = depth_file(data, image)
            path.parent.mkdir(exist_ok=True)
            assert cv2.imwrite(str(path), block_depth_mm(k))
    return data, images


def test_read_depth_is_metres_and_a_bad_file_is_named(tmp_path):
    path = tmp_path / "d.png"
    cv2.imwrite(str(path), np.full((4, 5), 750, np.uint16))
    depth = read_depth_m(path)
    assert depth.dtype == np.float32 and depth.shape == (4, 5)
    np.testing.assert_allclose(depth, 0.75)
    cv2.imwrite(str(path), np.full((4, 5), 75, np.uint8))
    with pytest.raises(DepthFileError, match=f"{path}: depth must be one 16-bit channel"):
        read_depth_m(path)
    (tmp_path / "t.png").write_text("text")
    with pytest.raises(DepthFileError, match="not a readable image"):
        read_depth_m(tmp_path / "t.png")


def test_a_data_dirs_depth_is_the_very_metres_the_node_reads_from_16uc1(tmp_path):
    """Training (a depth PNG) and the node (a 16UC1 message) turn the same millimetres into
    bit-identical metres, every one of the 65535 non-zero values (0 is none to both: 0 here,
    NaN there)."""
    millimetres = np.arange(1, 65536, dtype=np.uint16).reshape(255, 257)
    path = tmp_path / "every.png"
    assert cv2.imwrite(str(path), millimetres)
    trained = read_depth_m(path)
    node = depth_to_metres(scalar_to_fields(millimetres))
    assert trained.dtype == node.dtype == np.float32
    np.testing.assert_array_equal(trained.view(np.uint32), node.view(np.uint32))


def test_each_image_gets_its_depth_and_one_without_is_no_depth_named_once(tmp_path, rng):
    data, images = depth_data(tmp_path / "data", n_objects=3)
    geometry = plan_geometry(SIZE, SIZE, "full", 224)
    features = {image: Features(rng.normal(size=(16, 16, 4)).astype(np.float32),
                                np.ones((16, 16), np.float32), np.ones((16, 16), np.float32),
                                geometry) for image in images}
    warnings: list[str] = []
    out = data_depth_features(data, features, warnings.append)
    np.testing.assert_array_equal(out[images[0]].depth, patch_depth(
        read_depth_m(depth_file(data, images[0])), geometry))
    assert out[images[0]].tokens is features[images[0]].tokens
    height = out[images[0]].depth[..., DEPTH_NAMES.index("height_cm")]
    block = graspable_block(0).astype(bool)
    assert height[block].min() > 3.5 and np.abs(height[~block]).max() < 0.5
    assert out[images[2]].depth.shape == (16, 16, DEPTH_WIDTH) and not out[images[2]].depth.any()
    assert len(warnings) == 1
    assert "1 of 3 images have no usable depth" in warnings[0] and images[2] in warnings[0]
    assert "no depth file" in warnings[0] and "\n" not in warnings[0]


def test_data_depth_is_read_in_the_node_range_and_a_corrupt_file_is_no_depth(tmp_path, rng):
    """Training reads a frame's depth as the node does (a driver's 'invalid' 65.535 m is no
    depth, not a far table), and a file that is not 16-bit millimetres enters as no depth,
    named, instead of stopping the run."""
    data, images = depth_data(tmp_path / "data", n_objects=3)
    geometry = plan_geometry(SIZE, SIZE, "full", 224)
    features = {image: Features(rng.normal(size=(16, 16, 4)).astype(np.float32),
                                np.ones((16, 16), np.float32), np.ones((16, 16), np.float32),
                                geometry) for image in images}
    raw = cv2.imread(str(depth_file(data, images[0])), cv2.IMREAD_UNCHANGED)
    raw[: SIZE // 2] = 65535
    cv2.imwrite(str(depth_file(data, images[0])), raw)
    depth_file(data, images[1]).write_text("not a png")
    warnings: list[str] = []
    out = data_depth_features(data, features, warnings.append)
    ranged = read_depth_m(depth_file(data, images[0]))
    ranged[ranged > 10.0] = np.nan
    np.testing.assert_array_equal(out[images[0]].depth, patch_depth(ranged, geometry))
    assert not out[images[1]].depth.any()
    assert len(warnings) == 1 and images[1] in warnings[0] and "not a readable image" in \
        warnings[0]


def test_train_evaluate_and_crossval_a_depth_head_from_a_data_dir(tmp_path, tiny_dinov2_dir,
                                                                  capsys):
    """``train --head-kind depth`` reads the data directory's depth (naming the image
    without), the file says so, and ``evaluate`` and ``crossval`` score it on that depth."""
    data, images = depth_data(tmp_path / "data")
    backbone = ["--backbone", str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32",
                "--mode", "full", "--input-size", "224"]
    assert main(["collect", str(data.root), "--simulate-from", str(data.labels_path),
                 "--pairs", "150", "--rater-id", "sim_a", "--sampler", "random",
                 *backbone]) == 0
    head_path = tmp_path / "depth.safetensors"
    assert main(["train", str(data.root), "--head-kind", "depth", "-o", str(head_path),
                 *backbone]) == 0
    err = capsys.readouterr().err
    assert "1 of 6 images have no usable depth" in err and images[-1] in err
    head = load_head(head_path)
    assert head.info.kind == "depth" and head.info.inputs == ("token", "depth")
    assert head.needs_depth
    report_path = tmp_path / "r.json"
    assert main(["evaluate", str(data.root), "--head", str(head_path), "--json",
                 str(report_path), "--device", "cpu", "--dtype", "float32"]) == 0
    report = json.loads(report_path.read_text())
    assert report["patch"]["overall"]["head"]["auroc"] > 0.9
    cv_path = tmp_path / "cv.json"
    assert main(["crossval", str(data.root), "--folds", "2", "--seeds", "1", "--pairs", "40",
                 "--head-kind", "linear", "--head-kind", "depth", "--sampler", "random",
                 "--json", str(cv_path), *backbone]) == 0
    printed = capsys.readouterr().out
    assert "Difference from linear" in printed
    summary = json.loads(cv_path.read_text())["summary"]
    assert set(summary["differences"]) == {"depth"}
    assert summary["kinds"]["depth"]["top1_hit"]["n"] == 6
