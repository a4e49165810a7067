"""The web collector's page in a real browser: Debian's chromium driven by playwright.

`make test` installs chromium with apt-get when it runs as root (as CI does); where chromium
or playwright is missing these tests skip, saying which. Run as a script, this module writes
the README's screenshots (``test/`` on the path for its helpers):
``PYTHONPATH=.:test python test/gui/test_web_browser.py docs/web_collector.png`` and, with
``--cross``, ``docs/web_collector_cross.png``.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest
from web_harness import serving

from affordance_ros.gui import web, web_sessions
from affordance_ros.learn.cache import FeatureCache
from affordance_ros.learn.collect import CollectOptions

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
#: Headless without a network: without these chromium waits on connections it cannot make.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
VIEWPORT = {"width": 900, "height": 820}


@contextmanager
def chromium() -> Iterator:
    """A headless chromium page (playwright, Debian's browser; a fresh profile)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            # playwright's waits evaluate strings, which the page's CSP (no eval) refuses
            yield browser.new_page(viewport=VIEWPORT, bypass_csp=True)
        finally:
            browser.close()


@pytest.fixture(scope="module")
def browser_available() -> None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.skip("playwright (python) is not installed: pip install -r requirements.txt")
    if not Path(CHROMIUM).is_file():
        pytest.skip("Debian's chromium is not installed: `apt-get install chromium` (make "
                    "test does it when run as root)")


@pytest.fixture
def open_collection(tmp_path, tiny_backbone, browser_available):
    """open_collection(options) -> alice's collection (target 6) on a small data directory."""
    from annotation_data import make_data_dir

    data = make_data_dir(tmp_path / "data", labels=False)
    cache = FeatureCache(tmp_path / "features", backbone=tiny_backbone)
    opened = []

    def open_(options: CollectOptions) -> web_sessions.Collection:
        opened.append(web_sessions.open_collection(data, cache, web.load_tokens(data, ["alice"]),
                                                   options, target=6))
        return opened[-1]

    yield open_
    for collection in opened:
        collection.close()


@pytest.fixture
def collection(open_collection):
    """Pairs within one image."""
    return open_collection(CollectOptions(cross_share=0.0))


def wait_idle(page) -> None:
    page.wait_for_function("document.body.dataset.busy === '' && "
                           "document.body.dataset.status !== undefined")


def wait_new_pair(page, old: str) -> str:
    page.wait_for_function("old => document.getElementById('view').dataset.loaded && "
                           "document.getElementById('view').dataset.loaded !== old", arg=old)
    wait_idle(page)
    return page.get_attribute("#view", "data-pair")


def test_a_rater_answers_with_keys_and_clicks_and_a_reload_resumes(collection, tmp_path):
    alice = collection.raters["alice"]
    with serving(collection) as base, chromium() as page:
        page.goto(f"{base}/#{alice.token}")
        first = wait_new_pair(page, "")
        assert first == alice.pair_id
        assert page.text_content("#rater") == "alice"
        assert page.text_content("#count") == "0 / 6 answered, 0 skipped"
        assert drawn_boxes(page) == expected_boxes(collection.state(alice)["pair"])
        assert page.is_hidden("#side1") and page.is_hidden("#name0")
        shot = tmp_path / "page.png"
        page.screenshot(path=str(shot))
        assert_red_and_blue_boxes(shot)

        second = (page.keyboard.press("1"), wait_new_pair(page, first))[1]
        page.click("#b2")
        third = wait_new_pair(page, second)
        page.keyboard.press("k")
        fourth = wait_new_pair(page, third)
        assert page.text_content("#count") == "2 / 6 answered, 1 skipped"
        page.dblclick("#b1")                     # one answer, however many clicks
        fifth = wait_new_pair(page, fourth)
        page.wait_for_timeout(200)
        assert page.text_content("#count") == "3 / 6 answered, 1 skipped"

        page.reload()
        assert wait_new_pair(page, "") == fifth  # the same pair, the same progress
        assert page.text_content("#count").startswith("3 / 6 answered")
        assert page.eval_on_selector("#progress", "p => [p.value, p.max]") == [3, 6]

        page.keyboard.press("q")
        page.wait_for_function("document.body.dataset.status === 'stopped'")
        assert "your 3 answers are saved" in page.text_content("#message")
        assert page.is_disabled("#b1")
        page.click("#resume")
        wait_new_pair(page, fifth)
        assert page.text_content("#count").startswith("3 / 6 answered")
    rows = collection.data.preferences()
    assert [(r.query_index, r.label) for r in rows] == [(0, 1), (1, 0), (2, 1)]


def drawn_boxes(page) -> list[list]:
    """[picture, colour, label, x, y, w] of each box on the page."""
    return page.eval_on_selector_all(
        "#view rect", "rs => rs.map(r => [+r.closest('svg').id.slice(4), r.getAttribute("
        "'stroke'), r.nextElementSibling.textContent, +r.getAttribute('x'), "
        "+r.getAttribute('y'), +r.getAttribute('width')])")


def expected_boxes(pair: dict) -> list[list]:
    return [[side, b["colour"], b["label"], b["x"], b["y"], b["w"]]
            for side, picture in enumerate(pair["images"]) for b in picture["boxes"]]


def picture_pixels(page, side: int) -> np.ndarray:
    """The picture ``side`` as the page shows it (a screenshot of its SVG, RGB)."""
    png = page.locator(f"#view{side}").screenshot()
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR),
                        cv2.COLOR_BGR2RGB)


def test_a_cross_image_pair_shows_both_images_and_is_answered_by_key_and_click(
        open_collection, tmp_path):
    from affordance_ros.core.images import read_rgb

    collection = open_collection(CollectOptions("random", cross_share=1.0))
    data, alice = collection.data, collection.raters["alice"]
    shown = []
    with serving(collection) as base, chromium() as page:
        page.goto(f"{base}/#{alice.token}")
        first = wait_new_pair(page, "")
        pair = collection.state(alice)["pair"]
        shown.append(pair)
        images = [picture["image"] for picture in pair["images"]]
        assert len(images) == 2 and images[0] != images[1]
        assert drawn_boxes(page) == expected_boxes(pair)
        assert [b[:3] for b in drawn_boxes(page)] == [[0, "red", "1"], [1, "blue", "2"]]
        assert [page.text_content(f"#name{k}") for k in (0, 1)] == \
            [f"1: {images[0]}", f"2: {images[1]}"]
        left, right = (page.locator(f"#view{k}").bounding_box() for k in (0, 1))
        assert right["x"] >= left["x"] + left["width"] and right["y"] == left["y"]
        for side, image in enumerate(images):   # each picture is its image (grey means)
            rgb = cv2.resize(read_rgb(data.image_file(image)), (8, 8),
                             interpolation=cv2.INTER_AREA).astype(float)
            seen = cv2.resize(picture_pixels(page, side), (8, 8),
                              interpolation=cv2.INTER_AREA).astype(float)
            other = cv2.resize(read_rgb(data.image_file(images[1 - side])), (8, 8),
                               interpolation=cv2.INTER_AREA).astype(float)
            assert np.abs(seen - rgb).mean() < np.abs(seen - other).mean(), side
        shot = tmp_path / "page.png"
        page.screenshot(path=str(shot))
        assert_red_and_blue_boxes(shot)
        page.set_viewport_size({"width": 480, "height": 900})   # a phone: stacked
        left, right = (page.locator(f"#view{k}").bounding_box() for k in (0, 1))
        assert right["y"] >= left["y"] + left["height"]
        page.set_viewport_size(VIEWPORT)

        page.keyboard.press("1")
        second = wait_new_pair(page, first)
        shown.append(collection.state(alice)["pair"])
        page.click("#b2")
        third = wait_new_pair(page, second)
        shown.append(collection.state(alice)["pair"])
        page.dblclick("#b1")                     # one answer, however many clicks
        wait_new_pair(page, third)
        page.wait_for_timeout(200)
        assert page.text_content("#count") == "3 / 6 answered, 0 skipped"
    rows = data.preferences()
    assert [(r.query_index, r.label) for r in rows] == [(0, 1), (1, 0), (2, 1)]
    for row, pair in zip(rows, shown, strict=True):
        assert (row.image_path, row.image_path_j) == \
            tuple(picture["image"] for picture in pair["images"])
        assert row.object_id_j == data.object_id(row.image_path_j) != ""


def test_the_page_follows_pairs_within_and_across_images(open_collection):
    """Half the pairs across two images: each pair is drawn as the server describes it, the
    second picture and the captions only for a cross-image pair."""
    collection = open_collection(CollectOptions("random", cross_share=0.5, seed=1))
    alice = collection.raters["alice"]
    kinds = []
    with serving(collection) as base, chromium() as page:
        page.goto(f"{base}/#{alice.token}")
        shown = wait_new_pair(page, "")
        for _ in range(5):
            pair = collection.state(alice)["pair"]
            cross = len(pair["images"]) == 2
            kinds.append(cross)
            assert drawn_boxes(page) == expected_boxes(pair)
            assert page.is_visible("#side1") == cross == page.is_visible("#name0")
            page.keyboard.press("1")
            shown = wait_new_pair(page, shown)
    assert set(kinds) == {True, False}, kinds


def test_a_page_without_a_valid_token_says_so(collection):
    with serving(collection) as base, chromium() as page:
        page.goto(f"{base}/#{'x' * 22}")
        page.wait_for_function("document.getElementById('message').textContent !== ''")
        assert "not valid" in page.text_content("#message")
        assert page.is_disabled("#b1")
        page.goto(f"{base}/")
        page.reload()
        assert "no rater token" in page.text_content("#message")


def cell_centre(page, row: int, col: int, cols: int = 16) -> tuple[float, float]:
    box = page.locator(f'#cells rect[data-cell="{row * cols + col}"]').bounding_box()
    return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2


def drag(page, cells: list[tuple[int, int]], button: str) -> None:
    """Press on the first cell's centre, move over the others, release."""
    points = [cell_centre(page, r, c) for r, c in cells]
    page.mouse.move(*points[0])
    page.mouse.down(button=button)
    for point in points[1:]:
        page.mouse.move(*point, steps=4)
    page.mouse.up(button=button)


def test_the_painter_page_marks_erases_and_saves(collection):
    from affordance_ros.gui.painter import painted_grid

    alice = collection.raters["alice"]
    painting = web_sessions.Painting(collection.data, "full", 224)
    with serving(collection, painting) as base, chromium() as page:
        page.goto(f"{base}/paint#{alice.token}")
        page.wait_for_function("document.getElementById('view').dataset.loaded === '0'")
        assert page.text_content("#where").startswith("image 1 / 6")
        drag(page, [(2, 3), (2, 4), (2, 5), (3, 5)], "left")
        drag(page, [(2, 4)], "right")
        assert page.locator("#cells rect.marked").count() == 3
        assert page.text_content("#count") == "3 patches marked graspable (unsaved)"
        page.click("#next")
        page.wait_for_function("document.getElementById('view').dataset.loaded === '1'")
        page.keyboard.press("p")
        page.wait_for_function("document.getElementById('view').dataset.loaded === '0'")
        assert page.locator("#cells rect.marked").count() == 3
        assert page.text_content("#count") == "3 patches marked graspable (saved)"
    grid = painted_grid(collection.data, painting.images[0], "alice")
    assert sorted(zip(*np.nonzero(grid), strict=True)) == [(2, 3), (2, 5), (3, 5)]
    assert painted_grid(collection.data, painting.images[1], "alice").sum() == 0


def assert_red_and_blue_boxes(png: Path) -> None:
    """The screenshot shows pure red and pure blue box outlines."""
    bgr = cv2.imread(str(png)).astype(int)
    b, g, r = bgr[..., 0], bgr[..., 1], bgr[..., 2]
    assert ((r > 200) & (g < 60) & (b < 60)).sum() > 40, "no red box on the page"
    assert ((b > 200) & (g < 60) & (r < 60)).sum() > 40, "no blue box on the page"


def write_screenshot(path: Path, cross: bool = False) -> None:
    """The README's picture: rendered tabletop scenes, the embedded backbone, one rater a
    few answers in; with ``cross``, every pair across two images, shown once a pair spans
    two scenes (not two views of one)."""
    from affordance_ros.core.backbone import Backbone
    from affordance_ros.synthetic.demo import make_scene_data

    with tempfile.TemporaryDirectory() as tmp:
        data = make_scene_data(Path(tmp) / "data", "full", 224, n_scenes=2, views=2)
        cache = FeatureCache(Path(tmp) / "features",
                             backbone=Backbone("embedded", "cpu", "float32", "full", 224))
        collection = web_sessions.open_collection(data, cache, web.load_tokens(data, ["alice"]),
                                                  CollectOptions(cross_share=1.0 if cross else 0.0),
                                                  target=100)
        alice = collection.raters["alice"]
        for value in ["1", "2", "1", "skip", "2", "1"]:
            collection.answer(alice, alice.pair_id, value)
        while cross and len({data.object_id(p["image"]) for p in
                             collection.state(alice)["pair"]["images"]}) < 2:
            collection.answer(alice, alice.pair_id, "1")
        try:
            with serving(collection) as base, chromium() as page:
                page.goto(f"{base}/#{alice.token}")
                wait_new_pair(page, "")
                page.screenshot(path=str(path))
        finally:
            collection.close()
    print(f"-> {path} ({np.prod(cv2.imread(str(path)).shape[:2])} pixels)")


if __name__ == "__main__":
    write_screenshot(Path(sys.argv[1]), cross="--cross" in sys.argv[2:])
