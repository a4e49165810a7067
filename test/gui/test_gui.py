"""The collector and painter windows, headless: real matplotlib events into the canvas."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
from annotation_data import GRID, make_data_dir
from matplotlib.backend_bases import KeyEvent, MouseEvent
from matplotlib.patches import Rectangle

from affordance_ros.core.geometry import plan_geometry
from affordance_ros.gui import GuiError, event_patch, patch_box, show
from affordance_ros.gui.collector import CollectorWindow
from affordance_ros.gui.painter import PainterWindow
from affordance_ros.learn import collect
from affordance_ros.learn.cache import FeatureCache, data_features
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.records import DataError
from affordance_ros.learn.sampling import RandomSampler


@pytest.fixture(autouse=True)
def close_figures():
    yield
    plt.close("all")


@pytest.fixture
def data(tmp_path) -> DataDir:
    return make_data_dir(tmp_path / "data", labels=False)


def press(figure, key: str) -> None:
    canvas = figure.canvas
    canvas.callbacks.process("key_press_event", KeyEvent("key_press_event", canvas, key))


def mouse(figure, name: str, axes, u: float, v: float, button: int) -> None:
    """A mouse event at image pixel (u, v) of ``axes``."""
    x, y = axes.transData.transform((u, v))
    canvas = figure.canvas
    canvas.callbacks.process(name, MouseEvent(name, canvas, x, y, button=button))


def drag(window, cells: list[tuple[int, int]], button: int) -> None:
    """Press on the first patch's centre, move over the others, release."""
    geo = window.geometry
    centres = [geo.patch_centre(r, c) for r, c in cells]
    ax = window.axes
    mouse(window.figure, "button_press_event", ax, *centres[0], button)
    for u, v in centres[1:]:
        mouse(window.figure, "motion_notify_event", ax, u, v, button)
    mouse(window.figure, "button_release_event", ax, *centres[-1], button)


# -- collector -------------------------------------------------------------------------------
@pytest.fixture
def session(data, tmp_path, tiny_backbone):
    cache = FeatureCache(tmp_path / "features", backbone=tiny_backbone)
    features = data_features(data, cache, collect.split_images(data, "train"))
    return collect.Session(data, features, RandomSampler(seed=0), "alice", pairs=3)


def test_collector_keys_write_rows(data, session):
    window = CollectorWindow(session, data)
    shown = []
    for key in ["1", "k", "2", "x", "1"]:
        shown.append(session.current)
        press(window.figure, key)
    rows = data.preferences()
    assert [p.label for p in rows] == [1, 0, 1]
    answered = [shown[0], shown[2], shown[4]]      # "k" skipped, "x" ignored
    assert shown[3] == shown[4]
    for row, query in zip(rows, answered, strict=True):
        assert (row.image_path, row.row_i, row.col_i, row.row_j, row.col_j) == \
            (query.image_path, query.row_i, query.col_i, query.row_j, query.col_j)
        assert row.rater_id == "alice"
    assert [p.query_index for p in rows] == [0, 1, 2]
    assert session.current is None and session.summary.stopped == "done"
    assert not plt.fignum_exists(window.figure.number)


def test_collector_draws_both_patches_and_progress(data, session):
    window = CollectorWindow(session, data)
    query = session.current
    assert len(window.figure.axes) == 1
    boxes = [p for p in window.axes[0].patches if isinstance(p, Rectangle)]
    geo = session.features[query.image_path].geometry
    assert [b.get_xy() for b in boxes] == [
        pytest.approx(patch_box(geo, query.row_i, query.col_i)[:2]),
        pytest.approx(patch_box(geo, query.row_j, query.col_j)[:2])]
    assert [matplotlib.colors.to_hex(b.get_edgecolor()) for b in boxes] == \
        ["#ff0000", "#0000ff"]
    assert [t.get_text() for t in window.axes[0].texts] == ["1", "2"]
    assert "alice: 0/3 answered, 0 skipped" in window.axes[0].get_title()
    assert f"\n{query.image_path}\n" in window.axes[0].get_title()
    press(window.figure, "k")
    assert "0/3 answered, 1 skipped" in window.axes[0].get_title()


def test_collector_asks_the_question_of_the_data_directorys_task(data, tmp_path, tiny_backbone):
    cache = FeatureCache(tmp_path / "features", backbone=tiny_backbone)
    features = data_features(data, cache, collect.split_images(data, "train"))
    window = CollectorWindow(collect.Session(data, features, RandomSampler(seed=0), "al"), data)
    assert "Which patch looks more graspable? 1 red / 2 blue" in window.axes[0].get_title()
    window.session.close()
    data.task_path.write_text('{"task": "cut"}')
    window = CollectorWindow(collect.Session(data, features, RandomSampler(seed=0), "al"), data)
    assert window.session.question == "Which region looks better to cut with?"
    assert "Which region looks better to cut with? 1 red / 2 blue, k skip, q quit" in \
        window.axes[0].get_title()
    window.session.close()


def drawn_marks(window) -> list[tuple[int, str, str, tuple[float, float]]]:
    """(axes index, colour, label, box corner) of every box in the window."""
    marks = []
    for k, ax in enumerate(window.figure.axes):
        boxes = [p for p in ax.patches if isinstance(p, Rectangle)]
        for box, text in zip(boxes, ax.texts, strict=True):
            marks.append((k, matplotlib.colors.to_hex(box.get_edgecolor()), text.get_text(),
                          tuple(np.round(box.get_xy(), 6))))
    return marks


def test_collector_shows_a_cross_image_pair_side_by_side(data, tmp_path, tiny_backbone,
                                                         monkeypatch):
    """Image i with the red "1" on the left, image j with the blue "2" on the right, each
    titled with its file name; keys answer as for a pair within one image; a pair within one
    image after it is one picture again; each image is read once."""
    from affordance_ros.core.images import read_rgb
    from affordance_ros.gui import collector

    reads = []
    monkeypatch.setattr(collector, "read_rgb", lambda file: reads.append(file) or
                        read_rgb(file))
    cache = FeatureCache(tmp_path / "features", backbone=tiny_backbone)
    features = data_features(data, cache, collect.split_images(data, "train"))
    session = collect.Session(data, features, RandomSampler(seed=3, cross_share=0.5),
                              "alice", pairs=12)
    window = CollectorWindow(session, data)
    shown, kinds = [], set()
    while session.current is not None:
        query = session.current
        shown.append(query)
        images = [query.image_path, query.image_path_j] if query.image_path_j else \
            [query.image_path]
        kinds.add(len(images))
        axes = window.figure.axes
        assert len(axes) == len(images)
        for ax, image in zip(axes, images, strict=True):
            assert (ax.images[0].get_array() == read_rgb(data.image_file(image))).all()
        geo_i, geo_j = (features[image].geometry for image in (images[0], images[-1]))
        assert drawn_marks(window) == [
            (0, "#ff0000", "1", patch_box(geo_i, query.row_i, query.col_i)[:2]),
            (len(images) - 1, "#0000ff", "2", patch_box(geo_j, query.row_j, query.col_j)[:2])]
        if query.image_path_j:
            heading = window.figure.get_suptitle()
            assert f"alice: {len(shown) - 1}/12 answered" in heading
            assert "Which patch looks more graspable? 1 red / 2 blue, k skip, q quit" in heading
            assert [ax.get_title() for ax in axes] == [f"1: {images[0]}", f"2: {images[1]}"]
            assert [matplotlib.colors.to_hex(ax.title.get_color()) for ax in axes] == \
                ["#ff0000", "#0000ff"]
        else:
            assert window.figure.get_suptitle() == ""
            assert f"\n{query.image_path}\n" in axes[0].get_title()
        press(window.figure, "2" if len(shown) % 2 else "1")
    assert kinds == {1, 2}
    rows = data.preferences()
    assert [r.label for r in rows] == [0, 1] * 6
    for row, query in zip(rows, shown, strict=True):
        assert (row.image_path, row.row_i, row.col_i, row.image_path_j, row.row_j,
                row.col_j) == (query.image_path, query.row_i, query.col_i, query.image_path_j,
                               query.row_j, query.col_j)
        assert row.object_id_j == (data.object_id(row.image_path_j) if row.image_path_j
                                   else "")
    assert any(r.image_path_j for r in rows)
    assert sorted(reads) == sorted(set(reads)) and len(reads) == len(features)


def test_collector_q_ends_the_session(data, session):
    window = CollectorWindow(session, data)
    press(window.figure, "1")
    press(window.figure, "q")
    assert session.current is None and session.summary.stopped == "quit"
    assert len(data.preferences()) == 1
    press(window.figure, "1")                       # after the end: ignored
    assert len(data.preferences()) == 1


def test_show_refuses_a_headless_backend():
    with pytest.raises(GuiError, match="cannot open a window"):
        show()


# -- painter ---------------------------------------------------------------------------------
def painter(data: DataDir) -> PainterWindow:
    return PainterWindow(data, "bob", data.image_paths(), "full", 224)


def label_grid_of(data: DataDir, image_path: str) -> np.ndarray:
    rows = [p for p in data.labels() if p.image_path == image_path and p.rater_id == "bob"]
    assert len(rows) == GRID[0] * GRID[1]          # one row per patch, never duplicated
    grid = np.zeros(GRID, int)
    for p in rows:
        grid[p.row, p.col] = p.label
    return grid


def test_painter_drag_marks_right_drag_erases_n_saves(data):
    window = painter(data)
    first = window.image_path
    drag(window, [(2, 3), (2, 4), (2, 5), (2, 6)], button=1)
    drag(window, [(2, 5)], button=3)
    assert int(window.marked.sum()) == 3
    assert not data.labels_path.exists()            # nothing written before moving on
    press(window.figure, "n")
    grid = label_grid_of(data, first)
    assert sorted(zip(*np.nonzero(grid), strict=True)) == [(2, 3), (2, 4), (2, 6)]
    assert window.image_path != first
    assert {p.split for p in data.labels()} == {data.split_of(first)} == {"eval"}
    assert data.preprocessing() == {"mode": "full", "input_size": 224}


def test_painter_rewrites_an_image_instead_of_duplicating(data):
    window = painter(data)
    first = window.image_path
    drag(window, [(0, 0), (0, 1)], button=1)
    press(window.figure, "n")
    press(window.figure, "p")                       # back: the saved marks are shown
    assert window.image_path == first and int(window.marked.sum()) == 2
    drag(window, [(0, 1)], button=3)
    drag(window, [(5, 5)], button=1)
    press(window.figure, "n")
    grid = label_grid_of(data, first)
    assert sorted(zip(*np.nonzero(grid), strict=True)) == [(0, 0), (5, 5)]
    assert len(data.labels()) == 2 * GRID[0] * GRID[1]   # image 2 saved (empty) by "p"


def test_two_painters_saving_at_once_lose_nothing(data, monkeypatch):
    """Each save rewrites the whole labels file: without the lock, the second of two
    overlapping saves drops the first one's rows."""
    import threading
    import time

    from affordance_ros.gui.painter import save_image_labels

    first, second, third = data.image_paths()[:3]
    marked = np.ones(data.grid, bool)
    save_image_labels(data, third, "dave", marked)
    read = DataDir.labels

    def slow(self):
        rows = read(self)
        time.sleep(0.3)  # the other painter reads the same rows meanwhile
        return rows

    monkeypatch.setattr(DataDir, "labels", slow)
    painters = [threading.Thread(target=save_image_labels, args=(data, image, rater, marked))
                for image, rater in ((first, "bob"), (second, "carol"))]
    for thread in painters:
        thread.start()
    for thread in painters:
        thread.join()
    saved = {(label.image_path, label.rater_id) for label in read(data)}
    assert saved == {(first, "bob"), (second, "carol"), (third, "dave")}


def test_painter_resumes_at_the_first_unpainted_image(data):
    window = painter(data)
    drag(window, [(1, 1)], button=1)
    press(window.figure, "n")
    press(window.figure, "q")                       # saves image 2 too (nothing marked)
    assert not plt.fignum_exists(window.figure.number)
    again = painter(data)
    assert again.index == 2
    press(again.figure, "p")
    press(again.figure, "p")
    assert again.index == 0 and again.painted_before and int(again.marked.sum()) == 1
    other = PainterWindow(data, "carol", data.image_paths(), "full", 224)
    assert other.index == 0 and not other.marked.any()


def test_painter_saves_on_close_and_ignores_clicks_outside(data):
    window = painter(data)
    first = window.image_path
    mouse(window.figure, "button_press_event", window.axes, -50, -50, 1)
    mouse(window.figure, "button_release_event", window.axes, -50, -50, 1)
    drag(window, [(15, 15)], button=2)              # middle button: nothing
    assert not window.marked.any()
    drag(window, [(15, 15)], button=1)
    window.figure.canvas.callbacks.process("close_event", None)
    assert label_grid_of(data, first)[15, 15] == 1


def test_painter_refuses_an_image_without_a_split_before_opening(data):
    first = data.image_file(data.image_paths()[0])
    (data.images_dir / f"kettle_01_view0{first.suffix}").write_bytes(first.read_bytes())
    figures = plt.get_fignums()
    with pytest.raises(DataError, match=r"kettle_01.*no split"):
        PainterWindow(data, "bob", data.image_paths(), "full", 224)
    assert plt.get_fignums() == figures


def test_painter_refuses_another_grid(data):
    with pytest.raises(DataError, match="grid"):
        PainterWindow(data, "bob", data.image_paths(), "full", 448)


def test_event_patch_maps_pixels_and_crop_borders():
    geo = plan_geometry(100, 200, "crop", 224)      # wide frame: sides are cropped off
    u, v = geo.patch_centre(3, 4)
    assert event_patch(geo, float(u), float(v)) == (3, 4)
    assert event_patch(geo, 1.0, 50.0) is None      # left border, outside the crop
    assert event_patch(geo, -5.0, 50.0) is None     # outside the image
    x, y, w, h = patch_box(geo, 3, 4)
    assert x < u < x + w and y < v < y + h


def test_cli_gui_commands_need_a_display(data, tiny_dinov2_dir, capsys):
    from affordance_ros import cli

    assert cli.main(["paint", str(data.root), "--rater-id", "bob"]) == 2
    assert "cannot open a window" in capsys.readouterr().err
    assert cli.main(["collect", str(data.root), "--rater-id", "bob", "--backbone",
                     str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32"]) == 2
    assert "cannot open a window" in capsys.readouterr().err
