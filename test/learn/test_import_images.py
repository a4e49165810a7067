"""import-images: photo folders into a data directory, all or nothing; collect and paint
on frames of any size."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
from import_data import directory_contents, fail, pattern, photo, rows
from matplotlib.backend_bases import MouseEvent
from matplotlib.patches import Rectangle

from affordance_ros import cli
from affordance_ros.core.backbone import Backbone
from affordance_ros.core.images import read_rgb
from affordance_ros.core.picks import top_k
from affordance_ros.gui.collector import CollectorWindow
from affordance_ros.gui.painter import PainterWindow
from affordance_ros.learn import collect
from affordance_ros.learn.cache import FeatureCache, data_features
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.import_images import import_images
from affordance_ros.learn.sampling import Query, RandomSampler

SIDE = 28   # input 28, full mode: a 2x2 patch grid

@pytest.fixture(autouse=True)
def close_figures():
    yield
    plt.close("all")




# -- import-images -----------------------------------------------------------------------------
def test_photos_become_views_in_natural_order_with_a_mapping(tmp_path, capsys):
    src, data_dir = tmp_path / "photos", tmp_path / "data"
    photo(src / "mug_01" / "IMG_10.jpg", pattern(30, 40, 0), "JPEG")
    photo(src / "mug_01" / "IMG_2.JPG", pattern(50, 20, 1), "JPEG")
    photo(src / "knife_02" / "side.png", pattern(720, 1280, 2))
    (src / "knife_02" / "notes.txt").write_text("shot on the bench")
    (src / "knife_02" / ".DS_Store").write_bytes(b"\0")
    assert cli.main(["import-images", str(src), str(data_dir), "--split", "eval"]) == 0
    out = capsys.readouterr().out
    data = DataDir(data_dir)
    assert data.image_paths() == ["images/knife_02_view0.png", "images/mug_01_view0.jpg",
                                  "images/mug_01_view1.jpg"]
    assert f"{src}/mug_01/IMG_2.JPG -> images/mug_01_view0.jpg" in out
    assert f"{src}/mug_01/IMG_10.jpg -> images/mug_01_view1.jpg" in out
    assert "imported 2 objects (0 train, 2 eval), 3 images into" in out
    assert "ignored 1 entries that are not photos: knife_02/notes.txt" in out
    assert rows(data_dir / "imports.csv") == [
        {"source": str(src / "knife_02" / "side.png"), "image_path": "images/knife_02_view0.png"},
        {"source": str(src / "mug_01" / "IMG_2.JPG"), "image_path": "images/mug_01_view0.jpg"},
        {"source": str(src / "mug_01" / "IMG_10.jpg"), "image_path": "images/mug_01_view1.jpg"}]
    assert (data_dir / "images" / "mug_01_view1.jpg").read_bytes() == \
        (src / "mug_01" / "IMG_10.jpg").read_bytes()
    assert data.splits() == {"knife_02": "eval", "mug_01": "eval"}
    # photos carry no labels, so no preprocessing is recorded: they can be painted at any size
    assert not data.labels_path.exists() and data.preprocessing() is None
    assert not list(data_dir.glob(".import-*"))


def test_exif_orientation_is_honoured(tmp_path):
    landscape = np.zeros((40, 60, 3), np.uint8)
    landscape[:, :30] = 255            # white left half; orientation 6 turns it to the top
    photo(tmp_path / "src" / "cup_01" / "a.jpg", landscape, "JPEG", orientation=6)
    import_images(tmp_path / "src", tmp_path / "data", "train", progress=False)
    upright = read_rgb(tmp_path / "data" / "images" / "cup_01_view0.jpg")
    assert upright.shape == (60, 40, 3)
    assert upright[:25].mean() > 240 and upright[35:].mean() < 15


def test_category_names_folders_and_a_flat_folder_is_one_object(tmp_path):
    src = tmp_path / "src"
    for k, name in enumerate(("red mug", "mug_02", "03")):
        photo(src / name / "a.png", pattern(8, 8, k))
    report = import_images(src, tmp_path / "data", "auto", category="mug", progress=False)
    assert sorted(report.splits) == ["mug_02", "mug_03", "mug_red-mug"]
    assert sum(s == "eval" for s in report.splits.values()) == 1   # auto: a third, per category
    flat = tmp_path / "bottle_07"
    photo(flat / "1.png", pattern(8, 8, 7))
    photo(flat / "2.png", pattern(8, 8, 8))
    report = import_images(flat, tmp_path / "data", "train", progress=False)
    assert report.splits == {"bottle_07": "train"} and report.images == 2


def test_duplicates_and_clashes_are_refused_before_anything_is_written(tmp_path, capsys):
    src, data_dir = tmp_path / "src", tmp_path / "data"
    photo(src / "mug_01" / "a.png", pattern(8, 8, 0))
    assert cli.main(["import-images", str(src), str(data_dir), "--split", "train"]) == 0
    before = directory_contents(data_dir)
    again = tmp_path / "again"
    photo(again / "mug_01" / "b.png", pattern(8, 8, 1))
    assert "object 'mug_01' is already in" in fail(capsys, ["import-images", str(again),
                                                            str(data_dir)])
    copy = tmp_path / "copy"
    photo(copy / "cup_01" / "a.png", pattern(8, 8, 0))
    assert "the same image as" in fail(capsys, ["import-images", str(copy), str(data_dir)])
    twice = tmp_path / "twice"
    photo(twice / "cup_01" / "a.png", pattern(8, 8, 5))
    photo(twice / "cup_02" / "a.png", pattern(8, 8, 5))
    assert f"{twice}/cup_02/a.png: the same image as {twice}/cup_01/a.png" in fail(
        capsys, ["import-images", str(twice), str(data_dir)])
    clash = tmp_path / "clash"
    photo(clash / "red mug" / "a.png", pattern(8, 8, 6))
    photo(clash / "red-mug" / "a.png", pattern(8, 8, 7))
    assert "both become object 'mug_red-mug'" in fail(
        capsys, ["import-images", str(clash), str(data_dir), "--category", "mug"])
    assert directory_contents(data_dir) == before


def test_bad_photo_folders_answer_one_line_exit_2(tmp_path, capsys):
    data_dir = tmp_path / "data"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no photos (.jpg, .jpeg, .png)" in fail(capsys, ["import-images", str(empty),
                                                            str(data_dir)])
    texts = tmp_path / "texts" / "mug_01"
    texts.mkdir(parents=True)
    (texts / "readme.txt").write_text("hello")
    assert "no photos" in fail(capsys, ["import-images", str(texts.parent), str(data_dir)])
    (texts / "fake.jpg").write_text("not a picture")
    assert f"{texts}/fake.jpg: not a JPEG or PNG file" in fail(
        capsys, ["import-images", str(texts.parent), str(data_dir)])
    (texts / "fake.jpg").write_bytes(b"\xff\xd8\xff\xe0" + b"\0" * 64)
    assert "fake.jpg: no JPEG frame header (SOF) to read the image size from" in fail(
        capsys, ["import-images", str(texts.parent), str(data_dir)])
    named = tmp_path / "named"
    photo(named / "red mug" / "a.png", pattern(8, 8, 0))
    assert "folder name 'red mug' is not <category>_<id>" in fail(
        capsys, ["import-images", str(named), str(data_dir)])
    photo(named / "loose.png", pattern(8, 8, 1))
    assert "loose.png: a photo outside the object sub-folders" in fail(
        capsys, ["import-images", str(named), str(data_dir), "--category", "mug"])
    assert "no such directory" in fail(capsys, ["import-images", str(tmp_path / "nope"),
                                                str(data_dir)])
    odd = tmp_path / "odd" / "mug_01"   # a file name that is not UTF-8 (Latin-1 'café')
    photo(odd / "a.png", pattern(8, 8, 2))
    os.rename(os.fsencode(odd / "a.png"), os.fsencode(odd) + b"/caf\xe9.png")
    assert "caf\\udce9.png: the file name is not UTF-8; rename it" in fail(
        capsys, ["import-images", str(odd.parent), str(data_dir)])
    assert not data_dir.exists()


def test_import_images_takes_the_size_rule_and_message_of_heatmap_and_the_node(tmp_path,
                                                                               capsys):
    """Over max_pixels is refused in one line naming the size, as heatmap and the node
    refuse it (was: a 4100x4100 JPEG imported; a PNG header claiming 30000x30000 'not a
    readable image')."""
    import struct
    import zlib

    import cv2

    from affordance_ros.config import load_defaults

    limit = load_defaults()["max_pixels"]
    big = tmp_path / "big" / "mug_01" / "a.jpg"
    big.parent.mkdir(parents=True)
    assert cv2.imwrite(str(big), np.zeros((4100, 4100, 3), np.uint8))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + \
            struct.pack(">I", zlib.crc32(kind + data))

    claims = tmp_path / "claims" / "mug_02" / "a.png"
    claims.parent.mkdir(parents=True)
    claims.write_bytes(b"\x89PNG\r\n\x1a\n"
                       + chunk(b"IHDR", struct.pack(">IIBBBBB", 30000, 30000, 8, 2, 0, 0, 0))
                       + chunk(b"IDAT", zlib.compress(b"\0" * 100)) + chunk(b"IEND", b""))
    data_dir = tmp_path / "data"
    for path, (w, h) in ((big, (4100, 4100)), (claims, (30000, 30000))):
        message = f"{path}: {w}x{h} = {w * h} pixels exceeds max_pixels={limit}"
        assert fail(capsys, ["import-images", str(path.parent.parent), str(data_dir)]) == \
            f"affordance import-images: error: {message}"
        assert fail(capsys, ["heatmap", str(path), "-o", str(tmp_path / "out")]) == \
            f"affordance heatmap: error: {message}"
    assert not data_dir.exists()


# -- import-bag --------------------------------------------------------------------------------

BLOCK = {"wide": (slice(270, 450), slice(600, 900)), "portrait": (slice(480, 660),
                                                                    slice(220, 400))}


def bright_cells(backbone: Backbone, rgb: np.ndarray) -> set[tuple[int, int]]:
    """The patches of the MODEL INPUT that are entirely the bright block."""
    pixels, geo = backbone.preprocess(rgb)
    rows_, cols_ = geo.grid
    p = geo.patch_size
    cells = pixels.mean(axis=0).reshape(rows_, p, cols_, p).min(axis=(1, 3))
    return {(int(r), int(c)) for r, c in zip(*np.nonzero(cells > 1.5), strict=True)}


@pytest.mark.parametrize("mode", ["full", "crop"])
def test_collect_and_paint_draw_where_the_model_sees(tmp_path, tiny_dinov2_dir, mode):
    """A 1280x720 frame and a portrait photo (a landscape JPEG with EXIF orientation 6),
    each with a bright block: the collector's boxes, the painter's grid and cell under the
    mouse, and the top pick fall on the block where the model's input has it."""
    wide = np.full((720, 1280, 3), 20, np.uint8)
    wide[BLOCK["wide"]] = 230
    upright = np.full((900, 600, 3), 20, np.uint8)
    upright[BLOCK["portrait"]] = 230
    src = tmp_path / "src"
    photo(src / "bench_01" / "wide.png", wide)
    photo(src / "bench_02" / "portrait.jpg", np.rot90(upright).copy(), "JPEG", orientation=6)
    import_images(src, tmp_path / "data", "train", progress=False)
    data = DataDir(tmp_path / "data")
    backbone = Backbone(str(tiny_dinov2_dir), device="cpu", dtype="float32", mode=mode,
                        input_size=224)
    features = data_features(data, FeatureCache(tmp_path / "features", backbone=backbone),
                             data.image_paths(), progress=False)
    session = collect.Session(data, features, RandomSampler(seed=0), "alice", pairs=3)
    collector = CollectorWindow(session, data)
    painter = PainterWindow(data, "alice", data.image_paths(), mode, 224)
    for index, (image_path, kind) in enumerate(zip(data.image_paths(), BLOCK, strict=True)):
        rgb = read_rgb(data.image_file(image_path))
        assert rgb.shape[:2] == ((720, 1280) if kind == "wide" else (900, 600))
        ys, xs = BLOCK[kind]
        inside = set(bright_cells(backbone, rgb))
        assert len(inside) >= 4, inside
        geo = features[image_path].geometry
        (r, c), dark = min(inside), (geo.grid[0] - 1, 0)
        session.current = Query(image_path, r, c, *dark, np.nan, np.nan)
        collector.draw()
        red, blue = [p for p in collector.axes[0].patches if isinstance(p, Rectangle)]
        x, y = red.get_x() + red.get_width() / 2, red.get_y() + red.get_height() / 2
        assert xs.start <= x < xs.stop and ys.start <= y < ys.stop
        x, y = blue.get_x() + blue.get_width() / 2, blue.get_y() + blue.get_height() / 2
        assert not (xs.start <= x < xs.stop and ys.start <= y < ys.stop)

        painter.index = index
        painter._load()
        assert painter.geometry == geo
        centre = ((xs.start + xs.stop) / 2, (ys.start + ys.stop) / 2)
        lines = [seg for coll in painter.axes.collections if hasattr(coll, "get_segments")
                 for seg in coll.get_segments()]
        columns = sorted({float(s[0][0]) for s in lines if s[0][0] == s[1][0]})
        rows_ = sorted({float(s[0][1]) for s in lines if s[0][1] == s[1][1]})
        column = int(np.searchsorted(columns, centre[0])) - 1
        row = int(np.searchsorted(rows_, centre[1])) - 1
        assert (row, column) in inside       # the grid cell drawn around the block's centre
        ax = painter.axes
        px, py = ax.transData.transform(centre)
        for name in ("button_press_event", "button_release_event"):
            painter.figure.canvas.callbacks.process(
                name, MouseEvent(name, painter.figure.canvas, px, py, button=1))
        assert {tuple(map(int, cell)) for cell in np.argwhere(painter.marked)} == \
            {(row, column)}

        scores = np.zeros(geo.grid)
        scores[r, c] = 1.0
        best = top_k(scores, geo, 1)[0]
        assert xs.start <= best.u < xs.stop and ys.start <= best.v < ys.stop


# -- the loop on the demo bag ------------------------------------------------------------------
