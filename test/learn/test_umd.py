"""Tests for affordance_ros.learn.umd: UMD-i folders -> data directory with patch labels."""

from __future__ import annotations

import numpy as np
import pytest

from affordance_ros.core.geometry import patch_labels
from affordance_ros.core.images import write_png
from affordance_ros.learn.data import DataDir, DataError
from affordance_ros.learn.umd import GRASP, WRAP_GRASP, auto_split, import_umd, scan

SIDE = 28   # at input 28, mode full, a 28x28 frame is a 2x2 grid of 14x14-pixel patches


def ranks(grasp=None, wrap=None, side=SIDE):
    out = np.zeros((side, side, 7), np.uint8)
    out[..., 1:6] = 9
    for channel, cells in ((GRASP, grasp), (WRAP_GRASP, wrap)):
        out[..., channel] = 9 if cells is None else 0
        for (r0, r1, c0, c1), rank in (cells or {}).items():
            out[r0:r1, c0:c1, channel] = rank
    return out


def make_object(root, object_id, label_rank, frames=("00000001",), depth=True):
    folder = root / object_id
    folder.mkdir(parents=True)
    for frame in frames:
        stem = f"{object_id}_{frame}"
        rgb = np.full((*label_rank.shape[:2], 3), 90, np.uint8)
        write_png(folder / f"{stem}_rgb.jpg", rgb)   # PNG bytes; read_rgb decodes any format
        write_png(folder / f"{stem}_mask.jpg", rgb[..., 0])
        if depth:
            write_png(folder / f"{stem}_depth.png", np.zeros(label_rank.shape[:2], np.uint16))
        np.save(folder / f"{stem}_label_rank.npy", label_rank)


def test_patch_fraction_threshold_is_30_percent():
    region = np.zeros((SIDE, SIDE), bool)
    region[:14, :14] = True          # top-left: 100%
    region[:14, 14:19] = True        # top-right: 5/14 = 36%
    region[14:, :4] = True           # bottom-left: 4/14 = 29%
    np.testing.assert_array_equal(patch_labels(region, "full", 28), [[1, 1], [0, 0]])


def test_import_labels_split_and_skips(tmp_path):
    src = tmp_path / "src"
    # hammer: rank-1 grasp on the left column, rank-2 head (not graspable) on the right
    make_object(src, "hammer_01", ranks(grasp={(0, 28, 0, 14): 1, (0, 28, 14, 28): 2}))
    # mug: no rank-1 grasp, wrap-grasp rank 1 on the bottom row
    make_object(src, "mug_02", ranks(grasp={(0, 28, 0, 28): 2}, wrap={(14, 28, 0, 28): 1}),
                frames=("00000005", "00000007"), depth=False)
    make_object(src, "bowl_03", ranks())
    make_object(src, "wrap_tool_04", ranks(grasp={(0, 14, 0, 28): 1}))
    report = import_umd(src, tmp_path / "data", split="eval", mode="full", input_size=28,
                        progress=False)
    assert report.splits == dict.fromkeys(["hammer_01", "mug_02", "wrap_tool_04"], "eval")
    assert report.skipped == {"bowl_03": "no grasp or wrap-grasp rank-1 region"}
    assert report.images == 4 and report.labels == 16
    assert "skipped 1 (no grasp or wrap-grasp rank-1 region): bowl_03" in report.summary()
    assert sum("no depth file" in note for note in report.notes) == 2

    data = DataDir(tmp_path / "data", grid=(2, 2))
    assert data.image_paths() == ["images/hammer_01_view0.jpg", "images/mug_02_view0.jpg",
                                  "images/mug_02_view1.jpg", "images/wrap_tool_04_view0.jpg"]
    assert data.splits() == report.splits
    assert data.preprocessing() == {"mode": "full", "input_size": 28}
    np.testing.assert_array_equal(data.label_grid("images/hammer_01_view0.jpg"), [[1, 0], [1, 0]])
    np.testing.assert_array_equal(data.label_grid("images/mug_02_view1.jpg"), [[0, 0], [1, 1]])
    np.testing.assert_array_equal(data.label_grid("images/wrap_tool_04_view0.jpg"),
                                  [[1, 1], [0, 0]])
    assert {label.rater_id for label in data.labels()} == {"umd_gt"}
    assert (data.root / "depth" / "hammer_01_view0.png").is_file()
    assert (data.root / "masks" / "mug_02_view1.jpg").is_file()
    assert not (data.root / "depth" / "mug_02_view0.png").exists()
    assert (data.root / "images" / "hammer_01_view0.jpg").read_bytes() == \
        (src / "hammer_01" / "hammer_01_00000001_rgb.jpg").read_bytes()



def test_import_keeps_each_frames_pixel_region(tmp_path):
    """regions/<image stem>.png: the grasp rank-1 region (else wrap-grasp rank 1) at the
    image's pixels, for the pixel-level metrics."""
    src = tmp_path / "src"
    make_object(src, "hammer_01", ranks(grasp={(3, 20, 2, 9): 1, (0, 28, 14, 28): 2}))
    make_object(src, "mug_02", ranks(grasp={(0, 28, 0, 28): 2}, wrap={(20, 25, 5, 27): 1}))
    import_umd(src, tmp_path / "data", split="train", input_size=28, progress=False)
    data = DataDir(tmp_path / "data", grid=(2, 2))
    expected = {"images/hammer_01_view0.jpg": np.s_[3:20, 2:9],
                "images/mug_02_view0.jpg": np.s_[20:25, 5:27]}
    for image, where in expected.items():
        truth = np.zeros((SIDE, SIDE), bool)
        truth[where] = True
        np.testing.assert_array_equal(data.region(image, (SIDE, SIDE)), truth)
        assert data.region_file(image).parent.name == "regions"
    assert data.region("images/none_01_view0.jpg", (SIDE, SIDE)) is None
    with pytest.raises(DataError, match=r"hammer_01_view0.png: region is 28x28, its image .* "
                                        r"is 30x28"):
        data.region("images/hammer_01_view0.jpg", (28, 30))
    data.region_file("images/mug_02_view0.jpg").write_bytes(b"not a png")
    with pytest.raises(DataError, match=r"mug_02_view0\.png: not a readable PNG region"):
        data.region("images/mug_02_view0.jpg", (SIDE, SIDE))


def test_import_adds_objects_and_refuses_clashes(tmp_path):
    first, second = tmp_path / "a", tmp_path / "b"
    make_object(first, "knife_01", ranks(grasp={(0, 28, 0, 14): 1}))
    make_object(second, "knife_02", ranks(grasp={(0, 14, 0, 28): 1}))
    dest = tmp_path / "data"
    import_umd(first, dest, split="train", input_size=28, progress=False)
    import_umd(second, dest, split="eval", input_size=28, progress=False)
    data = DataDir(dest, grid=(2, 2))
    assert data.splits() == {"knife_01": "train", "knife_02": "eval"}
    assert len(data.labels()) == 8
    before = data.labels_path.read_bytes()
    with pytest.raises(DataError, match="object 'knife_01' is already in"):
        import_umd(first, dest, split="train", input_size=28, progress=False)
    with pytest.raises(DataError, match="annotated with full 28px, not crop 28px"):
        import_umd(second, dest, split="train", mode="crop", input_size=28, progress=False)
    assert data.labels_path.read_bytes() == before


def test_scan_errors(tmp_path):
    with pytest.raises(DataError, match="no such directory"):
        scan(tmp_path / "nope")
    with pytest.raises(DataError, match="no UMD-i object folders"):
        scan(tmp_path)
    make_object(tmp_path, "cup_01", ranks())
    (tmp_path / "cup_01" / "cup_01_00000001_label_rank.npy").unlink()
    with pytest.raises(DataError, match=r"missing cup_01_00000001_label_rank\.npy"):
        scan(tmp_path)
    with pytest.raises(DataError, match="split 'test' is not one of train, eval, auto"):
        import_umd(tmp_path, tmp_path / "d", split="test")
    with pytest.raises(DataError, match="input_size must be a positive multiple of 14"):
        import_umd(tmp_path, tmp_path / "d", input_size=100)
    with pytest.raises(DataError, match="mode must be one of"):
        import_umd(tmp_path, tmp_path / "d", mode="stretch")


def test_auto_split_is_stratified_and_deterministic():
    objects = [f"mug_{i:02d}" for i in range(13)] + [f"knife_{i:02d}" for i in range(7)] + \
        ["pot_01", "cup_01", "cup_02"]
    split = auto_split(objects, seed=0)
    assert split == auto_split(list(reversed(objects)), seed=0)
    evals = {c: sum(s == "eval" for o, s in split.items() if o.startswith(c))
             for c in ("mug", "knife", "pot", "cup")}
    assert evals == {"mug": 4, "knife": 2, "pot": 0, "cup": 1}
    assert auto_split(objects, seed=1) != split


def test_real_umd_import(umd_dir, tmp_path):
    report = import_umd(umd_dir, tmp_path / "umd", split="auto", mode="full", input_size=224,
                        progress=False)
    assert len(report.splits) == 54 and len(report.skipped) == 10
    assert all(obj.startswith("bowl_") for obj in report.skipped)
    assert sum(s == "eval" for s in report.splits.values()) == 16
    data = DataDir(tmp_path / "umd")
    assert len(data.image_paths()) == 54 and len(data.labels()) == 54 * 256
    for path in ("images/hammer_01_view0.jpg", "images/mug_01_view0.jpg"):
        grid = data.label_grid(path)
        assert 0 < (grid == 1).sum() < 128 and (grid >= 0).all()
