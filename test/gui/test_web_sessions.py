"""Tests for affordance_ros.gui.web_sessions, called directly (test_web.py drives the same
classes over HTTP): a rater's pair ids and the answers they take, what is on disk when an
answer returns, the answered pairs kept for ``--overlap``, quit, resume and target, the
images a rater may fetch, and the painter's state and saves."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from affordance_ros.gui import web_sessions
from affordance_ros.gui.painter import painted_grid
from affordance_ros.learn.collect import CollectOptions
from affordance_ros.learn.csvfiles import read_preferences
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.overlap import OverlapFirst
from affordance_ros.learn.records import DataError

TOKENS = {"alice": "a" * 22, "bob": "b" * 22}


@pytest.fixture
def collection(data, cache):
    """collection(tokens, options, **open_collection's) -> an open Collection, closed at
    the end (closing twice is harmless); ``data`` and ``cache``: conftest.py's."""
    opened: list[web_sessions.Collection] = []

    def open_(tokens=TOKENS, options: CollectOptions | None = None, **kwargs):
        opened.append(web_sessions.open_collection(data, cache, tokens,
                                                   options or CollectOptions(), **kwargs))
        return opened[-1]

    yield open_
    for made in opened:
        made.close()


def rows(data: DataDir, rater: str | None = None) -> list[tuple[str, int, int]]:
    return [(r.rater_id, r.query_index, r.label)
            for r in read_preferences(data.preferences_path, data.grid)
            if rater in (None, r.rater_id)]


def test_each_rater_opens_with_a_pair_and_its_own_id(collection):
    opened = collection()
    assert sorted(opened.raters) == ["alice", "bob"]
    alice, bob = opened.raters["alice"], opened.raters["bob"]
    assert (alice.token, bob.token) == (TOKENS["alice"], TOKENS["bob"])
    assert alice.pair_id and bob.pair_id and alice.pair_id != bob.pair_id
    state = opened.state(alice)
    assert {k: state[k] for k in ("rater", "target", "status", "answered", "skipped")} == \
        {"rater": "alice", "target": None, "status": "open", "answered": 0, "skipped": 0}
    pair = state["pair"]
    assert pair["id"] == alice.pair_id
    assert [p["image"] for p in pair["images"]] == list(alice.session.current.images)
    assert sum(len(p["boxes"]) for p in pair["images"]) == 2   # the two patches compared
    for picture in pair["images"]:
        geo = opened.features[picture["image"]].geometry
        assert (picture["width"], picture["height"]) == (geo.width, geo.height)


def test_an_answer_is_on_disk_when_it_returns_and_a_repeat_or_a_stale_id_writes_nothing(
        collection, data):
    opened = collection()
    alice = opened.raters["alice"]
    first = alice.pair_id
    status, state = opened.answer(alice, first, "1")
    assert status == 200 and state["answered"] == 1 and rows(data) == [("alice", 0, 1)]
    assert alice.pair_id not in ("", first) and state["pair"]["id"] == alice.pair_id
    assert first in alice.done_ids
    assert opened.answer(alice, first, "2") == (200, opened.state(alice))   # a retry
    assert opened.answer(alice, "not-a-pair", "2") == (409, opened.state(alice))
    assert opened.answer(opened.raters["bob"], alice.pair_id, "1")[0] == 409  # not bob's
    status, state = opened.answer(alice, alice.pair_id, "skip")
    assert status == 200 and (state["answered"], state["skipped"]) == (1, 1)
    opened.answer(alice, alice.pair_id, "2")
    assert rows(data) == [("alice", 0, 1), ("alice", 1, 0)]


def test_only_answered_pairs_are_kept_for_the_overlap(collection):
    """Bob's skipped pair is not kept (it is older, so it would be replayed first), his
    answered one is, and is alice's first replay once her opening pair is answered."""
    opened = collection(overlap=2)
    alice, bob = opened.raters["alice"], opened.raters["bob"]
    assert isinstance(alice.session.sampler, OverlapFirst)
    skipped = bob.session.current.unordered_pair
    opened.answer(bob, bob.pair_id, "skip")
    answered = bob.session.current.unordered_pair
    opened.answer(bob, bob.pair_id, "1")
    assert skipped != answered
    opened.answer(alice, alice.pair_id, "1")   # her first pair was drawn at the start
    assert alice.session.current.unordered_pair == answered
    assert opened.pairs.shared("alice") == 0
    opened.answer(alice, alice.pair_id, "2")
    assert opened.pairs.shared("alice") == 1 and opened.pairs.shared("bob") == 0
    assert alice.session.sampler.remaining == 1


def test_quit_stops_resume_goes_on_and_the_target_ends_a_rater(collection, data):
    opened = collection(target=2)
    alice = opened.raters["alice"]
    shown, session = alice.pair_id, alice.session
    assert opened.resume(alice)["pair"]["id"] == shown and alice.session is session  # open
    opened.answer(alice, alice.pair_id, "1")
    status, state = opened.answer(alice, alice.pair_id, "quit")
    assert (status, state["status"], state["pair"], alice.pair_id) == (200, "stopped", None, "")
    assert opened.images_of(alice, "") is None
    resumed = opened.resume(alice)
    assert resumed["status"] == "open" and resumed["answered"] == 1 and alice.pair_id
    assert opened.answer(alice, alice.pair_id, "2")[1]["status"] == "done"
    assert opened.resume(alice)["status"] == "done"
    assert rows(data, "alice") == [("alice", 0, 1), ("alice", 1, 0)]
    opened.close()
    again = collection(target=2)   # a restart: target met, no session, answers counted
    alice = again.raters["alice"]
    assert alice.session is None and again.answers(alice) == 2
    assert again.state(alice)["status"] == "done"
    assert again.answer(alice, "any", "1")[0] == 409 and len(rows(data)) == 2
    assert again.raters["bob"].session is not None


def test_a_rater_gets_the_images_of_its_current_pair_only(collection, data):
    opened = collection()
    alice, bob = opened.raters["alice"], opened.raters["bob"]
    images = opened.images_of(alice, alice.pair_id)
    assert images == alice.session.current.images
    assert opened.images_of(alice, bob.pair_id) is None
    assert opened.images_of(bob, alice.pair_id) is None
    jpeg = opened.jpeg(images[0])
    decoded = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (224, 224, 3)
    assert opened.jpeg(images[0]) is jpeg   # encoded once, then cached
    readable = data.image_file(images[0]).read_bytes()
    for outside in ("secret.png", "../secret.png"):   # the data root (its CSVs), above it
        (data.root / outside).write_bytes(readable)   # readable images: only the check
        assert opened.jpeg(outside) is None           # refuses them


def test_the_painter_resumes_at_the_first_unpainted_image_and_saves_a_raters_marks(data):
    painting = web_sessions.Painting(data, "full", 224)
    assert painting.images == data.image_paths() and painting.first_unpainted("alice") == 0
    state = painting.state("alice", 0)
    assert (state["rows"], state["cols"], len(state["cells"])) == (*data.grid, 256)
    assert state["marked"] == "" and state["count"] == len(data.image_paths())
    marks = np.zeros(data.grid, bool)
    marks[4, 5:9] = True
    text = "".join("1" if v else "0" for v in marks.ravel())
    assert painting.save("alice", 0, text)["marked"] == text
    assert (painted_grid(data, painting.images[0], "alice") == marks).all()
    assert painting.first_unpainted("alice") == 1 and painting.first_unpainted("bob") == 0
    assert data.preprocessing() == {"mode": "full", "input_size": 224}
    for bad in ("1" * 255, "2" * 256):
        with pytest.raises(web_sessions.WebError, match="marked must be 256 characters"):
            painting.save("alice", 1, bad)
    assert painted_grid(data, painting.images[1], "alice") is None


def test_the_painter_refuses_a_grid_that_is_not_the_data_directorys_and_no_images(
        data, tmp_path):
    with pytest.raises(DataError, match="is not the data directory's"):
        web_sessions.Painting(data, "full", 112).state("alice", 0)
    empty = DataDir(tmp_path / "empty", data.grid)
    empty.images_dir.mkdir(parents=True)
    with pytest.raises(web_sessions.WebError, match="no images to paint"):
        web_sessions.Painting(empty, "full", 224)
