"""`affordance serve`: the web collector's sessions, durability, idempotency and security
over HTTP (Starlette's TestClient, and a real server process for kill -9)."""

from __future__ import annotations

import json
import re
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from starlette.testclient import TestClient
from web_harness import serving

from affordance_ros import cli
from affordance_ros.cli import learning as cli_learning
from affordance_ros.core.geometry import plan_geometry
from affordance_ros.gui import pair_boxes, patch_box, web, web_sessions
from affordance_ros.learn.collect import CollectError, CollectOptions
from affordance_ros.learn.csvfiles import read_preferences
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.sampling import DEFAULT_CROSS_SHARE

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def open_web(data, cache):
    """open_web(raters, **options) -> (Collection, TestClient); closed at the end."""
    opened = []

    def open_(raters=("alice", "bob"), target=None, overlap=0, sampler="active", cross=0.0):
        tokens = web.load_tokens(data, raters)
        collection = web_sessions.open_collection(data, cache, tokens,
                                                  CollectOptions(sampler, cross_share=cross),
                                                  target, overlap)
        client = TestClient(web.create_app(collection, web_sessions.Painting(data, "full", 224)))
        client.__enter__()
        opened.append(client)
        return collection, client

    yield open_
    for client in opened:
        client.__exit__(None, None, None)


def auth(collection, name: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {collection.raters[name].token}"}


def state(client, collection, name: str) -> dict:
    response = client.get("/api/state", headers=auth(collection, name))
    assert response.status_code == 200, response.text
    return response.json()


def answer(client, collection, name: str, value: str, pair: str | None = None):
    pair = pair or state(client, collection, name)["pair"]["id"]
    return client.post("/api/answer", headers=auth(collection, name),
                       json={"pair": pair, "answer": value})


# -- security --------------------------------------------------------------------------------
def test_every_request_but_the_static_page_needs_a_valid_token(open_web):
    _, client = open_web()
    assert client.get("/").status_code == 200
    assert client.get("/static/collect.js").status_code == 200
    assert client.get("/paint").status_code == 200
    for method, path in [("get", "/api/state"), ("post", "/api/answer"),
                         ("post", "/api/resume"), ("get", "/api/image/x/0"),
                         ("get", "/api/paint/state"), ("post", "/api/paint/save"),
                         ("get", "/api/paint/image/0")]:
        missing = getattr(client, method)(path)
        assert missing.status_code == 401, path
        assert missing.headers["www-authenticate"] == "Bearer"
        wrong = getattr(client, method)(path, headers={"Authorization": "Bearer " + "a" * 22})
        assert wrong.status_code == 403, path
        assert "error" in wrong.json()
    assert client.get("/api/state", headers={"Authorization": "Basic xyz"}).status_code == 401


def test_a_rater_cannot_answer_or_see_another_raters_pair(open_web):
    collection, client = open_web()
    bob_pair = state(client, collection, "bob")["pair"]["id"]
    stolen = answer(client, collection, "alice", "1", pair=bob_pair)
    assert stolen.status_code == 409
    assert stolen.json()["rater"] == "alice" and stolen.json()["pair"]["id"] != bob_pair
    image = client.get(f"/api/image/{bob_pair}/0", headers=auth(collection, "alice"))
    assert image.status_code == 409
    assert state(client, collection, "bob")["pair"]["id"] == bob_pair
    assert read_preferences(collection.data.preferences_path, collection.data.grid) == []


def test_request_bodies_are_limited_and_checked(open_web):
    collection, client = open_web()
    headers = auth(collection, "alice")
    big = client.post("/api/answer", headers=headers, content=b"{" + b" " * web.MAX_BODY_BYTES)
    assert big.status_code == 413
    assert client.post("/api/answer", headers=headers, content=b"not json").status_code == 400
    nested = b"[" * 2048 + b"]" * 2048   # 4 KB, under the limit, too deep for json.loads
    for path in ("/api/answer", "/api/paint/save"):
        deep = client.post(path, headers=headers, content=nested)
        assert (deep.status_code, deep.json()) == (400, {"error": "the body is not JSON"}), path
    pair = state(client, collection, "alice")["pair"]["id"]
    for body in [{"pair": pair, "answer": "3"}, {"pair": pair}, {"pair": 7, "answer": "1"},
                 {"pair": "x" * 65, "answer": "1"}, {"pair": pair, "answer": ["1"]}, ["1"]]:
        assert client.post("/api/answer", headers=headers, json=body).status_code == 400
    assert state(client, collection, "alice")["answered"] == 0


def test_responses_carry_the_security_headers(open_web):
    _, client = open_web()
    page = client.get("/")
    assert "script-src 'self'" in page.headers["content-security-policy"]
    assert page.headers["x-content-type-options"] == "nosniff"
    assert page.headers["referrer-policy"] == "no-referrer"


def test_images_come_only_from_the_current_pair_and_the_images_directory(open_web, tmp_path):
    collection, client = open_web()
    pair = state(client, collection, "alice")["pair"]
    response = client.get(f"/api/image/{pair['id']}/0", headers=auth(collection, "alice"))
    assert response.status_code == 200 and response.headers["content-type"] == "image/jpeg"
    decoded = cv2.imdecode(np.frombuffer(response.content, np.uint8), cv2.IMREAD_COLOR)
    picture = pair["images"][0]
    assert decoded.shape[:2] == (picture["height"], picture["width"])
    outside = tmp_path / "secret.png"
    outside.write_bytes(collection.data.image_file(picture["image"]).read_bytes())
    (collection.data.images_dir / "evil_01_view0.png").symlink_to(outside)
    assert collection.jpeg("images/evil_01_view0.png") is None
    assert collection.jpeg("images/../../secret.png") is None


def test_tokens_persist_privately_and_can_be_renewed(data):
    first = web.load_tokens(data, ["alice", "bob"])
    assert all(re.fullmatch(r"[A-Za-z0-9_-]{16,}", t) for t in first.values())
    assert len(set(first.values())) == 2
    path = data.root / web.TOKENS_FILE
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert web.load_tokens(data, ["bob", "alice"]) == first       # a restart keeps the URLs
    assert web.load_tokens(data, ["alice", "carol"])["alice"] == first["alice"]
    renewed = web.load_tokens(data, ["alice"], renew=True)
    assert renewed["alice"] != first["alice"]
    assert json.loads(path.read_text())["bob"] == first["bob"]
    path.write_text(json.dumps({"alice": "short"}))
    with pytest.raises(web_sessions.WebError, match="URL-safe"):
        web.load_tokens(data, ["alice"])
    path.write_text("[")
    with pytest.raises(web_sessions.WebError, match="not JSON"):
        web.load_tokens(data, ["alice"])
    path.write_text(json.dumps({"alice": "a" * 22, "bob": "a" * 22}))
    with pytest.raises(web_sessions.WebError, match="same token"):
        web.load_tokens(data, ["alice", "bob"])
    with pytest.raises(web_sessions.WebError, match="no such data directory"):
        web.load_tokens(DataDir(data.root / "missing"), ["alice"])


def test_serve_binds_loopback_by_default_and_warns_for_another_host(open_web, monkeypatch):
    import uvicorn

    collection, _ = open_web()
    ran = []
    monkeypatch.setattr(uvicorn.Server, "run", lambda self, sockets: ran.append(sockets))
    lines, warnings = [], []
    web.serve(collection, "127.0.0.1", 0, None, lines.append, warnings.append)
    sock = ran[-1][0]
    assert sock.getsockname()[0] == "127.0.0.1"
    port = sock.getsockname()[1]
    sock.close()
    assert warnings == []
    assert lines == [f"{name}: http://127.0.0.1:{port}/#{rater.token}"
                     for name, rater in collection.raters.items()]
    monkeypatch.setattr(web, "bind", lambda host, port: _FakeSocket())
    web.serve(collection, "0.0.0.0", 8080, None, lines.append, warnings.append)
    assert len(warnings) == 1 and "0.0.0.0" in warnings[0] and "unencrypted" in warnings[0]
    assert web.is_loopback("localhost") and web.is_loopback("::1")
    assert not web.is_loopback("192.0.2.1") and not web.is_loopback("example.org")


class _FakeSocket:
    def getsockname(self):
        return ("0.0.0.0", 8080)


def test_cli_serve_defaults_and_bad_raters(data, capsys, monkeypatch):
    parsed = {}
    with monkeypatch.context() as patch:
        patch.setattr(cli_learning, "run_serve", lambda args, defaults: parsed.update(vars(args)))
        cli.main(["serve", str(data.root), "--raters", "alice"])
    assert parsed["host"] == "127.0.0.1" and parsed["port"] == 8080
    for raters, what in [("alice,alice", "named twice"), ("alice,,bob", "empty rater id"),
                         ("sim_a", "reserved for simulated raters"),
                         ("alice,b\x07b", "rater_id 'b\\x07b' has the control character")]:
        assert cli.main(["serve", str(data.root), "--raters", raters]) == 2
        err = capsys.readouterr().err.strip()
        assert what in err and err.count("\n") == 0, err
    assert not (data.root / web.TOKENS_FILE).exists()
    assert cli.main(["serve", str(data.root), "--raters", "alice", "--target", "0"]) == 2
    assert "--target must be at least 1" in capsys.readouterr().err
    assert not (data.root / web.TOKENS_FILE).exists()
    assert cli.main(["serve", str(data.root), "--raters", "alice", "--cross-image", "1.5"]
                    ) == 2
    assert "cross-image share must be in [0, 1], got 1.5" in capsys.readouterr().err
    assert not (data.root / web.TOKENS_FILE).exists()


def test_cli_serve_shows_the_cross_image_share_asked_for(data, tiny_dinov2_dir, monkeypatch):
    served = []
    monkeypatch.setattr(web, "serve", lambda collection, *args, **kwargs: served.append(
        collection.options.cross_share))
    for extra, share in [([], DEFAULT_CROSS_SHARE), (["--cross-image", "1"], 1.0)]:
        assert cli.main(["serve", str(data.root), "--raters", "alice", "--port", "0",
                         "--backbone", str(tiny_dinov2_dir), "--mode", "full", *extra]) == 0
        assert served[-1] == share


# -- sessions, answers, resume ---------------------------------------------------------------
@pytest.mark.parametrize("cross", [0.0, 1.0])
def test_state_pictures_and_boxes_are_the_desktop_collectors(open_web, cross):
    """A pair within one image is one picture with both boxes; a cross-image pair is image
    i with the red "1", then image j with the blue "2"."""
    collection, client = open_web(cross=cross)
    pair = state(client, collection, "alice")["pair"]
    query = collection.raters["alice"].session.current
    images = [query.image_path, query.image_path_j] if cross else [query.image_path]
    assert bool(query.image_path_j) == bool(cross)
    assert [picture["image"] for picture in pair["images"]] == images
    geometries = [collection.features[image].geometry for image in images]
    for picture, geo in zip(pair["images"], geometries, strict=True):
        assert (picture["width"], picture["height"]) == (geo.width, geo.height)
    expected = [(side, label, colour, (x + 0.5, y + 0.5, w, h))
                for label, colour, side, (x, y, w, h) in pair_boxes(query, geometries)]
    got = [(side, b["label"], b["colour"], (b["x"], b["y"], b["w"], b["h"]))
           for side, picture in enumerate(pair["images"]) for b in picture["boxes"]]
    assert [g[:3] for g in got] == [e[:3] for e in expected] == \
        [(0, "1", "red"), (len(images) - 1, "2", "blue")]
    for g, e in zip(got, expected, strict=True):
        assert g[3] == pytest.approx(e[3])
    cell = 224 // 16   # full mode at 224 px: a patch is 14 original pixels
    assert [g[3] for g in got] == [(query.col_i * cell, query.row_i * cell, cell, cell),
                                   (query.col_j * cell, query.row_j * cell, cell, cell)]


def test_the_image_route_serves_the_current_pairs_pictures_only(open_web, data):
    from affordance_ros.core.images import read_rgb

    collection, client = open_web(cross=1.0)
    headers = auth(collection, "alice")
    pair = state(client, collection, "alice")["pair"]
    decoded = []
    for side in range(len(pair["images"])):
        response = client.get(f"/api/image/{pair['id']}/{side}", headers=headers)
        assert response.status_code == 200 and response.headers["content-type"] == "image/jpeg"
        bgr = cv2.imdecode(np.frombuffer(response.content, np.uint8), cv2.IMREAD_COLOR)
        decoded.append(_patch_means(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
    truth = [_patch_means(read_rgb(data.image_file(p["image"]))) for p in pair["images"]]
    for side in (0, 1):   # each picture is its own image (JPEG: close, not equal)
        assert np.abs(decoded[side] - truth[side]).mean() < 5 < \
            np.abs(decoded[side] - truth[1 - side]).mean()
    for side in ["2", "-1", "x", "01", "1.0", "%2E%2E"]:
        assert client.get(f"/api/image/{pair['id']}/{side}", headers=headers
                          ).status_code == 404, side
    assert client.get(f"/api/image/{pair['id']}", headers=headers).status_code == 404
    answer(client, collection, "alice", "1", pair["id"])
    for side in ("0", "1"):   # a stale pair: neither of its pictures
        assert client.get(f"/api/image/{pair['id']}/{side}", headers=headers
                          ).status_code == 409
    collection.close()
    within, client2 = open_web(raters=("carol",), cross=0.0)
    carol = state(client2, within, "carol")["pair"]["id"]
    assert client2.get(f"/api/image/{carol}/0", headers=auth(within, "carol")
                       ).status_code == 200
    assert client2.get(f"/api/image/{carol}/1", headers=auth(within, "carol")
                       ).status_code == 404


def _patch_means(rgb: np.ndarray) -> np.ndarray:
    """An image's 16 x 16 patch means: what JPEG keeps of the tests' textured noise."""
    return cv2.resize(rgb, (16, 16), interpolation=cv2.INTER_AREA).astype(float)


def test_a_cross_image_answer_is_a_row_with_patch_js_image(open_web, data):
    collection, client = open_web(cross=1.0)
    first = state(client, collection, "alice")["pair"]
    answer(client, collection, "alice", "2", first["id"])
    (row,) = collection.data.preferences()
    picture_i, picture_j = first["images"]
    assert (row.image_path, row.image_path_j, row.object_id_j) == \
        (picture_i["image"], picture_j["image"], data.object_id(picture_j["image"]))
    assert ((row.row_i, row.col_i), (row.row_j, row.col_j), row.label) == \
        (_cell(picture_i["boxes"][0]), _cell(picture_j["boxes"][0]), 0)


def test_answers_are_rows_and_a_repeated_answer_writes_nothing(open_web):
    collection, client = open_web()
    first = state(client, collection, "alice")["pair"]
    assert answer(client, collection, "alice", "1", first["id"]).json()["answered"] == 1
    again = answer(client, collection, "alice", "2", first["id"])    # double click / retry
    assert again.status_code == 200 and again.json()["answered"] == 1
    second = again.json()["pair"]
    assert second["id"] != first["id"]
    assert answer(client, collection, "alice", "skip").json()["skipped"] == 1
    assert answer(client, collection, "alice", "2").json()["answered"] == 2
    rows = collection.data.preferences()
    assert [(r.rater_id, r.query_index, r.label) for r in rows] == \
        [("alice", 0, 1), ("alice", 1, 0)]
    assert (rows[0].image_path, rows[0].row_i, rows[0].col_i) == \
        (first["images"][0]["image"], *_cell(first["images"][0]["boxes"][0]))


def _cell(box: dict) -> tuple[int, int]:
    return int(box["y"] // box["h"]), int(box["x"] // box["w"])


def test_target_ends_a_rater_and_a_restart_resumes(open_web):
    collection, client = open_web(target=3)
    for _ in range(2):
        answer(client, collection, "alice", "1")
    pair = state(client, collection, "alice")["pair"]
    assert state(client, collection, "alice")["answered"] == 2
    collection.close()

    again, client2 = open_web(target=3)
    resumed = state(client2, again, "alice")
    assert resumed["answered"] == 2 and resumed["status"] == "open"
    assert resumed["pair"]["id"] != pair["id"]
    assert answer(client2, again, "alice", "2").json()["status"] == "done"
    done = state(client2, again, "alice")
    assert done["pair"] is None and done["answered"] == 3
    assert answer(client2, again, "alice", "1", "whatever").status_code == 409
    again.close()
    final, client3 = open_web(target=3)
    assert state(client3, final, "alice")["status"] == "done"
    assert [r.query_index for r in final.data.preferences(raters={"alice"})] == [0, 1, 2]


def test_quit_stops_and_resume_opens_a_new_session(open_web):
    collection, client = open_web()
    answer(client, collection, "alice", "1")
    stopped = answer(client, collection, "alice", "quit").json()
    assert stopped["status"] == "stopped" and stopped["pair"] is None
    assert collection.raters["alice"].session.summary.stopped == "quit"
    resumed = client.post("/api/resume", headers=auth(collection, "alice")).json()
    assert resumed["status"] == "open" and resumed["answered"] == 1
    assert answer(client, collection, "alice", "2").json()["answered"] == 2
    assert [r.query_index for r in collection.data.preferences()] == [0, 1]


def test_a_pair_id_from_before_a_restart_gets_the_current_pair(open_web):
    collection, client = open_web()
    old = state(client, collection, "alice")["pair"]["id"]
    collection.close()
    again, client2 = open_web()
    stale = answer(client2, again, "alice", "1", old)
    assert stale.status_code == 409 and stale.json()["pair"]["id"] != old
    assert again.data.preferences() == []


@pytest.mark.parametrize("cross", [0.0, 1.0])
def test_overlap_shows_pairs_other_raters_answered_first(open_web, cross):
    """Bob's pairs (across images with ``cross``: rebuilt from the CSV as such) come first
    for alice, whose own pairs are within one image."""
    collection, client = open_web(raters=("bob",), cross=cross)
    bob = []
    for _ in range(3):
        bob.append(state(client, collection, "bob")["pair"])
        answer(client, collection, "bob", "1")
    collection.close()

    def key(pair):
        return tuple((p["image"], tuple(sorted(_cell(b) for b in p["boxes"])))
                     for p in pair["images"])

    collection, client = open_web(raters=("alice", "bob"), overlap=2)
    shown = []
    for value in ["1", "skip", "2", "1"]:
        shown.append(state(client, collection, "alice")["pair"])
        answer(client, collection, "alice", value)
    bob_pairs = [key(p) for p in bob]
    assert {len(p) for p in bob_pairs} == {2 if cross else 1}
    # the skipped replay does not count: three replays shown, two answered
    assert [key(p) for p in shown[:3]] == bob_pairs
    assert key(shown[3]) not in bob_pairs
    collection.close()
    # a restart counts the overlap already answered: none is left for alice
    collection, client = open_web(raters=("alice", "bob"), overlap=3)
    assert collection.raters["alice"].session.sampler.remaining == 1


def test_overlap_picks_up_answers_given_while_serving(open_web):
    collection, client = open_web(raters=("alice", "bob"), overlap=5)
    bob_first = state(client, collection, "bob")["pair"]
    answer(client, collection, "bob", "1")
    answer(client, collection, "alice", "1")    # her first pair was drawn at the start
    assert state(client, collection, "alice")["pair"]["images"] == bob_first["images"]


def test_concurrent_raters_lose_and_duplicate_nothing(data, cache):
    """Eight raters answering at once from threads, each answer sent twice."""
    names = [f"r{k}" for k in range(8)]
    collection = web_sessions.open_collection(data, cache, web.load_tokens(data, names),
                                              CollectOptions("random"))
    locks = {name: threading.Lock() for name in names}   # the app's per-rater lock
    acked = {name: 0 for name in names}

    def rater(name: str) -> None:
        for _ in range(15):
            with locks[name]:
                pair = collection.raters[name].pair_id
            for _ in range(2):
                with locks[name]:
                    status, body = collection.answer(collection.raters[name], pair, "1")
                assert status == 200
            acked[name] = body["answered"]

    threads = [threading.Thread(target=rater, args=(n,)) for n in names]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    collection.close()
    rows = read_preferences(data.preferences_path, data.grid)
    assert len(rows) == 8 * 15 and set(acked.values()) == {15}
    for name in names:
        assert [r.query_index for r in rows if r.rater_id == name] == list(range(15))


def test_one_answer_per_pair_however_many_arrive_at_once(data, cache):
    """Twelve copies of one answer sent at once over HTTP: one row (the app takes a rater's
    requests one at a time; its answers run in worker threads)."""
    import httpx

    collection = web_sessions.open_collection(data, cache, web.load_tokens(data, ["alice"]),
                                              CollectOptions())
    headers = auth(collection, "alice")
    body = {"pair": collection.raters["alice"].pair_id, "answer": "1"}
    replies = []
    with serving(collection) as base:
        def send() -> None:
            with httpx.Client(base_url=base, headers=headers, timeout=30) as client:
                replies.append(client.post("/api/answer", json=body))

        threads = [threading.Thread(target=send) for _ in range(12)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert [r.status_code for r in replies] == [200] * 12
    assert {r.json()["answered"] for r in replies} == {1}
    assert len(read_preferences(data.preferences_path, data.grid)) == 1


def test_a_collection_that_cannot_start_says_why(data, cache):
    with pytest.raises(CollectError, match="--target"):
        web_sessions.open_collection(data, cache, {"alice": "a" * 22}, CollectOptions(), target=0)
    with pytest.raises(web_sessions.WebError, match="no raters"):
        web_sessions.open_collection(data, cache, {}, CollectOptions())
    with pytest.raises(CollectError, match="rater id"):
        web_sessions.open_collection(data, cache, {"al ice ": "a" * 22}, CollectOptions())


# -- the painter -----------------------------------------------------------------------------
def paint_state(client, collection, name, index=None) -> dict:
    query = "" if index is None else f"?index={index}"
    response = client.get(f"/api/paint/state{query}", headers=auth(collection, name))
    assert response.status_code == 200, response.text
    return response.json()


def test_the_web_painter_saves_what_the_desktop_painter_saves(open_web):
    from affordance_ros.gui.painter import painted_grid

    collection, client = open_web()
    data = collection.data
    first = paint_state(client, collection, "alice")
    assert (first["index"], first["count"], first["marked"]) == (0, 6, "")
    assert (first["rows"], first["cols"]) == data.grid and len(first["cells"]) == 256
    x, y, w, h = patch_box(plan_geometry(224, 224, "full", 224), 2, 3)
    assert first["cells"][2 * 16 + 3] == pytest.approx([x + 0.5, y + 0.5, w, h])
    marks = np.zeros(data.grid, bool)
    marks[2, 3:6] = True
    text = "".join("1" if v else "0" for v in marks.ravel())
    for _ in range(2):   # a second save replaces the rows, as the desktop painter does
        saved = client.post("/api/paint/save", headers=auth(collection, "alice"),
                            json={"index": 0, "marked": text})
        assert saved.status_code == 200 and saved.json()["marked"] == text
    assert (painted_grid(data, first["image"], "alice") == marks).all()
    assert len([r for r in data.labels() if r.rater_id == "alice"]) == 256
    assert data.preprocessing() == {"mode": "full", "input_size": 224}
    assert paint_state(client, collection, "alice")["index"] == 1   # resumes after it
    assert paint_state(client, collection, "bob")["index"] == 0     # another rater's own
    assert paint_state(client, collection, "bob", 0)["marked"] == ""
    image = client.get("/api/paint/image/5", headers=auth(collection, "bob"))
    assert image.status_code == 200 and image.headers["content-type"] == "image/jpeg"


def test_the_web_painter_refuses_bad_marks_and_indices(open_web):
    collection, client = open_web()
    headers = auth(collection, "alice")
    for body in [{"index": 0, "marked": "1" * 255}, {"index": 0, "marked": "2" * 256},
                 {"index": 6, "marked": "0" * 256}, {"index": -1, "marked": "0" * 256},
                 {"index": "0", "marked": "0" * 256}, {"marked": "0" * 256}]:
        assert client.post("/api/paint/save", headers=headers, json=body).status_code in \
            (400, 404), body
    for index in ["6", "-1", "x", "../0", "٣", "３", "+3", "3 "]:   # ASCII digits only
        assert client.get("/api/paint/state", params={"index": index}, headers=headers
                          ).status_code == 404, index
        assert client.get(f"/api/paint/image/{index}", headers=headers).status_code == 404, \
            index
    assert client.get("/api/paint/image/99", headers=headers).status_code == 404
    assert not collection.data.labels_path.exists()


# -- a real server: kill -9 and restart ------------------------------------------------------
def start_server(data: DataDir, tiny_dinov2_dir: Path, cache_dir: Path, *extra: str):
    """`affordance serve` on a free port; returns (process, {rater: url})."""
    command = [sys.executable, "-m", "affordance_ros.cli", "serve", str(data.root),
               "--raters", "alice,bob", "--port", "0", "--backbone", str(tiny_dinov2_dir),
               "--mode", "full", "--cache-dir", str(cache_dir), *extra]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, cwd=REPO)
    urls = {}
    deadline = time.monotonic() + 60
    while len(urls) < 2 and time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break
        match = re.match(r"^(\w+): (http://\S+)$", line.strip())
        if match:
            urls[match.group(1)] = match.group(2)
    if len(urls) < 2:
        process.kill()
        raise AssertionError(f"server did not start: {process.stderr.read()[-2000:]}")
    return process, urls


def test_kill_9_loses_no_acknowledged_answer_and_a_restart_resumes(data, tiny_dinov2_dir,
                                                                   tmp_path):
    import httpx

    process, urls = start_server(data, tiny_dinov2_dir, tmp_path / "features")
    try:
        base, token = urls["alice"].split("/#")
        headers = {"Authorization": f"Bearer {token}"}
        with httpx.Client(base_url=base, headers=headers, timeout=10) as client:
            for _ in range(5):
                pair = client.get("/api/state").json()["pair"]["id"]
                assert client.post("/api/answer", json={"pair": pair, "answer": "1"}
                                   ).json()["answered"] >= 1
            last = client.get("/api/state").json()["pair"]["id"]
            sender = threading.Thread(target=_post_quietly,
                                      args=(client, {"pair": last, "answer": "2"}))
            sender.start()
            time.sleep(0.005)
            process.send_signal(signal.SIGKILL)
            process.wait(10)
            sender.join(10)
    finally:
        process.kill()
        process.wait(10)
    rows = read_preferences(data.preferences_path, data.grid)   # whole rows, no duplicate
    assert [r.query_index for r in rows] in ([0, 1, 2, 3, 4], [0, 1, 2, 3, 4, 5])

    process, again = start_server(data, tiny_dinov2_dir, tmp_path / "features")
    try:
        base, same = again["alice"].split("/#")
        assert same == token                                   # the same URL (but the port)
        with httpx.Client(base_url=base, headers=headers, timeout=10) as client:
            resumed = client.get("/api/state").json()
            assert resumed["answered"] == len(rows)
            retry = client.post("/api/answer", json={"pair": last, "answer": "2"})
            assert retry.status_code == 409                   # written or not, never twice
    finally:
        process.terminate()
        process.wait(10)
    assert len(read_preferences(data.preferences_path, data.grid)) == len(rows)
    assert "alice: " in process.stdout.read()


def _post_quietly(client, body) -> None:
    import httpx

    try:
        client.post("/api/answer", json=body)
    except httpx.HTTPError:   # the server is being killed under it
        pass


def test_web_load_bench_runs(tiny_dinov2_dir):
    """bench/web_load.py for 2 s (the README's figures come from its full 30 s run)."""
    done = subprocess.run([sys.executable, str(REPO / "bench" / "web_load.py"), "--seconds",
                           "2", "--raters", "4", "--images", "2", "--backbone",
                           str(tiny_dinov2_dir)], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert re.search(r"^answer -> next pair: p50 [\d.]+ ms, p99 [\d.]+ ms", done.stdout,
                     re.MULTILINE), done.stdout
    assert re.search(r"^rows: (\d+) written = (\1) acknowledged, 0 duplicated", done.stdout,
                     re.MULTILINE), done.stdout


def test_the_page_is_installed_with_the_package(tmp_path):
    subprocess.run([sys.executable, "setup.py", "-q", "build_py", "--build-lib", str(tmp_path)],
                   cwd=REPO, check=True, capture_output=True)
    static = tmp_path / "affordance_ros" / "gui" / "static"
    assert sorted(p.name for p in static.iterdir()) == sorted(
        p.name for p in web.STATIC_DIR.iterdir())
