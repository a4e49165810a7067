"""Tests for affordance_ros.learn.umd: UMD-i folders -> data directory with patch labels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from import_data import rows

from affordance_ros.core.geometry import patch_labels
from affordance_ros.core.images import write_png
from affordance_ros.learn import dataimport
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.records import DataError
from affordance_ros.learn.umd import (
    AFFORDANCES,
    GRASP,
    WRAP_GRASP,
    auto_split,
    import_umd,
    scan,
)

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


def test_import_umd_commits_all_or_nothing_too(tmp_path, monkeypatch):
    src = tmp_path / "src"
    make_object(src, "knife_01", ranks(grasp={(0, 28, 0, 14): 1}), frames=("1", "2"))
    place, calls = dataimport._place, []

    def failing(staged: Path, target: Path) -> None:
        calls.append(target)
        if len(calls) == 4:   # both depth files and a mask in place
            raise OSError(28, "No space left on device")
        place(staged, target)

    monkeypatch.setattr(dataimport, "_place", failing)
    with pytest.raises(OSError, match="No space left"):
        import_umd(src, tmp_path / "data", "train", input_size=28, progress=False)
    assert not (tmp_path / "data").exists()
    monkeypatch.undo()
    import_umd(src, tmp_path / "data", "train", input_size=28, progress=False)
    assert [r["source"] for r in rows(tmp_path / "data" / "imports.csv")] == [
        str(src / "knife_01" / f"knife_01_{k}_rgb.jpg") for k in "12"]


def with_channel(label_rank, channel, cells):
    out = label_rank.copy()
    out[..., channel] = 0
    for (r0, r1, c0, c1), rank in cells.items():
        out[r0:r1, c0:c1, channel] = rank
    return out


def test_an_affordance_channel_labels_its_rank_1_region_and_others_all_negative(tmp_path):
    src = tmp_path / "src"
    cut = AFFORDANCES.index("cut")
    make_object(src, "knife_01", with_channel(ranks(grasp={(0, 28, 0, 14): 1}), cut,
                                              {(0, 14, 14, 28): 1, (14, 28, 14, 28): 2}))
    make_object(src, "mug_02", ranks(grasp={(0, 28, 0, 28): 2}, wrap={(14, 28, 0, 28): 1}))
    make_object(src, "bowl_03", ranks())
    report = import_umd(src, tmp_path / "cut", split="eval", input_size=28, progress=False,
                        affordance="cut")
    assert report.splits == dict.fromkeys(["bowl_03", "knife_01", "mug_02"], "eval")
    assert report.skipped == {} and report.positives == 1
    assert "(1 cut)" in report.summary()
    assert "2 object(s) without cut, all their labels negative: bowl_03, mug_02" in \
        report.summary()
    data = DataDir(tmp_path / "cut", grid=(2, 2))
    assert data.task() == "cut"
    np.testing.assert_array_equal(data.label_grid("images/knife_01_view0.jpg"), [[0, 1], [0, 0]])
    for image in ("images/mug_02_view0.jpg", "images/bowl_03_view0.jpg"):
        np.testing.assert_array_equal(data.label_grid(image), [[0, 0], [0, 0]])

    only = import_umd(src, tmp_path / "only", split="eval", input_size=28, progress=False,
                      affordance="cut", only_with_affordance=True)
    assert list(only.splits) == ["knife_01"]
    assert only.skipped == dict.fromkeys(["bowl_03", "mug_02"], "no cut rank-1 region")
    # graspable keeps its rule: the bowl, without a grasp region, is skipped either way.
    assert import_umd(src, tmp_path / "g", split="eval", input_size=28, progress=False
                      ).skipped == {"bowl_03": "no grasp or wrap-grasp rank-1 region"}
    assert DataDir(tmp_path / "g", grid=(2, 2)).task() == "graspable"


def test_one_data_directory_per_task(tmp_path):
    src, dest = tmp_path / "src", tmp_path / "data"
    make_object(src, "knife_01", ranks(grasp={(0, 28, 0, 14): 1}))
    make_object(tmp_path / "more", "knife_02", ranks(grasp={(0, 28, 0, 14): 1}))
    import_umd(src, dest, split="train", input_size=28, progress=False, affordance="cut")
    before = (dest / "affordance_eval_allobjects.csv").read_bytes()
    with pytest.raises(DataError, match=r"the data is of the task 'cut', not 'scoop' \(one "):
        import_umd(tmp_path / "more", dest, split="train", input_size=28, progress=False,
                   affordance="scoop")
    assert (dest / "affordance_eval_allobjects.csv").read_bytes() == before
    import_umd(tmp_path / "more", dest, split="train", input_size=28, progress=False,
               affordance="cut")
    assert len(DataDir(dest, grid=(2, 2)).labels()) == 8
    with pytest.raises(DataError, match="affordance 'knife' is not one of graspable, grasp"):
        import_umd(src, tmp_path / "x", input_size=28, affordance="knife")


def test_the_auto_split_does_not_depend_on_the_affordance(tmp_path):
    src = tmp_path / "src"
    scoop = AFFORDANCES.index("scoop")
    for i in range(6):
        make_object(src, f"bowl_{i:02d}", ranks())
        make_object(src, f"spoon_{i:02d}", with_channel(ranks(grasp={(0, 28, 0, 14): 1}),
                                                        scoop, {(0, 28, 14, 28): 1}))
    splits = {affordance: import_umd(src, tmp_path / affordance, input_size=28,
                                     progress=False, affordance=affordance,
                                     only_with_affordance=only).splits
              for affordance, only in (("graspable", False), ("scoop", False),
                                       ("contain", True), ("grasp", True))}
    assert splits["contain"] == {} and len(splits["scoop"]) == 12
    for affordance in ("graspable", "grasp"):
        assert splits[affordance] == {o: s for o, s in splits["scoop"].items()
                                      if o.startswith("spoon")}
    assert sum(s == "eval" for s in splits["scoop"].values()) == 4


def test_cli_import_umd_affordance_options(tmp_path, capsys):
    from affordance_ros.cli import main

    src = tmp_path / "src"
    wrap = AFFORDANCES.index("wrap_grasp")
    make_object(src, "mug_01", ranks(grasp={(0, 28, 0, 28): 2}, wrap={(14, 28, 0, 28): 1}))
    make_object(src, "knife_02", with_channel(ranks(grasp={(0, 28, 0, 14): 1}), wrap, {}))
    assert main(["import-umd", str(src), str(tmp_path / "w"), "--split", "train",
                 "--grid-size", "28", "--affordance", "wrap-grasp",
                 "--only-with-affordance"]) == 0
    out = capsys.readouterr().out
    assert "imported 1 objects" in out and "(2 wrap_grasp)" in out and "knife_02" in out
    assert DataDir(tmp_path / "w", grid=(2, 2)).task() == "wrap_grasp"
    with pytest.raises(SystemExit) as exit_info:
        main(["import-umd", str(src), str(tmp_path / "x"), "--split", "train",
              "--affordance", "knife"])
    assert exit_info.value.code == 2 and "invalid choice: 'knife'" in capsys.readouterr().err


def test_real_umd_cut_import_keeps_the_graspable_split(umd_dir, tmp_path):
    graspable = import_umd(umd_dir, tmp_path / "g", progress=False)
    cut = import_umd(umd_dir, tmp_path / "cut", progress=False, affordance="cut")
    assert len(cut.splits) == 64 and cut.skipped == {}
    assert {o: s for o, s in cut.splits.items() if o in graspable.splits} == graspable.splits
    data = DataDir(tmp_path / "cut")
    having = [image for image in data.image_paths() if (data.label_grid(image) == 1).any()]
    assert {data.object_id(image).split("_")[0] for image in having} == \
        {"knife", "scissors", "shears"}
