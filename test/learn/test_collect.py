"""The collection loop: rows written, resume, crash safety, the simulated rater, the CLI."""

from __future__ import annotations

import codecs
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from annotation_data import GRID, OBJECTS, graded_truth, image_names, make_data_dir

from affordance_ros import cli
from affordance_ros.learn import collect
from affordance_ros.learn.cache import FeatureCache, data_features
from affordance_ros.learn.collect import CollectError, CollectOptions, Session, start_session
from affordance_ros.learn.csvfiles import next_query_index, read_labels
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.sampling import RandomSampler, SamplingError
from affordance_ros.learn.simulated_rater import RaterError, SimulatedRater, graspable_grids


@pytest.fixture
def data(tmp_path) -> DataDir:
    return make_data_dir(tmp_path / "data")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("features")


@pytest.fixture
def cache(cache_dir, tiny_backbone) -> FeatureCache:
    return FeatureCache(cache_dir, backbone=tiny_backbone)


def ground_truth_rater(data: DataDir, flip: float = 0.0, seed: int = 0) -> SimulatedRater:
    labels = read_labels(data.labels_path, data.grid, set(data.image_paths()))
    return SimulatedRater(graspable_grids(labels, data.grid), flip, seed)


def graded_rater(flip: float = 0.0, seed: int = 0) -> SimulatedRater:
    """Answers from tie-free graded graspability (a fractional-area stand-in).

    The 0/1 painted labels leave most pairs of the tiny random backbone's features tied: its
    "objectness" avoids the bright block, so the most uncertain pairs are background ones."""
    return SimulatedRater({name: graded_truth(k) for k, name in enumerate(image_names())},
                          flip, seed)


def simulate(data, cache, rater_id="sim_a", pairs=20, flip=0.0, **options) -> collect.Summary:
    rater = graded_rater(flip)
    session = start_session(data, cache, rater_id, CollectOptions(pairs=pairs, **options),
                            rater=rater)
    return collect.run(session, rater.answer)


def truth_of(image_path: str) -> np.ndarray:
    return graded_truth(image_names().index(image_path))


def test_simulated_session_writes_one_full_row_per_answer(data, cache):
    summary = simulate(data, cache, pairs=20)
    assert summary.answered == 20 and summary.stopped == "done"
    assert summary.shown == 20 + summary.skipped
    rows = data.preferences()
    assert [p.query_index for p in rows] == list(range(20))
    for p in rows:
        assert p.rater_id == "sim_a"
        assert OBJECTS[p.object_id] == OBJECTS[p.object_j] == "train"
        assert p.label == int(truth_of(p.image_path)[p.row_i, p.col_i] >
                              truth_of(p.image_j)[p.row_j, p.col_j])
        assert 0 <= p.pair_uncertainty <= 1 and 0 <= p.pool_mean_uncertainty <= 1
    assert len({p.unordered_pair for p in rows}) == 20


def test_painted_labels_drive_the_simulated_rater(data, cache):
    """From the labels CSV (0/1): ties skipped, answers follow the painted grid."""
    rater = ground_truth_rater(data)
    session = start_session(data, cache, "sim_a", CollectOptions(sampler="random", pairs=10),
                            rater=rater)
    summary = collect.run(session, rater.answer)
    assert summary.answered == 10 and summary.skipped == rater.skipped > 0
    grids = rater.graspable
    for p in data.preferences():
        assert p.label == int(grids[p.image_path][p.row_i, p.col_i] >
                              grids[p.image_path][p.row_j, p.col_j])


def test_resume_continues_query_index_and_replays_answers(data, cache):
    simulate(data, cache, pairs=12)
    rater = graded_rater()
    session = start_session(data, cache, "sim_a", CollectOptions(pairs=5), rater=rater)
    assert session.summary.resumed_from == 12
    assert len(session.sampler.head) == 12          # earlier answers trained the online head
    collect.run(session, rater.answer)
    rows = data.preferences()
    assert [p.query_index for p in rows] == list(range(17))
    assert len({p.unordered_pair for p in rows}) == 17   # nothing shown twice across sessions
    assert next_query_index(data.preferences_path, "sim_a") == 17
    assert next_query_index(data.preferences_path, "sim_b") == 0


def test_killed_session_loses_no_answer(data, cache, tiny_dinov2_dir):
    """SIGKILL after 7 answers: 7 complete rows on disk, and the next session resumes."""
    cached = data_features(data, cache, collect.split_images(data, "train"))
    assert cached  # cached now: the child reads features without a backbone
    script = textwrap.dedent(f"""
        import os, signal
        from affordance_ros.learn.cache import BackboneSettings, FeatureCache
        from affordance_ros.learn.collect import CollectOptions, start_session
        from affordance_ros.learn.datadir import DataDir
        data = DataDir({str(data.root)!r}, {GRID!r})
        cache = FeatureCache({str(cache.directory)!r}, BackboneSettings(
            {str(tiny_dinov2_dir)!r}, "float32", "full", 224, "cpu"))
        session = start_session(data, cache, "ann", CollectOptions(sampler="random"))
        for n in range(100):
            session.submit(1 + n % 2)
            if n == 6:
                os.kill(os.getpid(), signal.SIGKILL)
    """)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == -9, result.stderr
    rows = data.preferences()
    assert [p.query_index for p in rows] == list(range(7))
    assert [p.label for p in rows] == [1, 0, 1, 0, 1, 0, 1]
    assert all(math.isnan(p.pair_uncertainty) for p in rows)   # random pairs: no score
    assert next_query_index(data.preferences_path, "ann") == 7


def test_skip_and_quit_write_nothing(data, cache):
    features = data_features(data, cache, collect.split_images(data, "train"))
    session = Session(data, features, RandomSampler(seed=0), "ann")
    first = session.current
    second = session.submit("skip")
    assert second is not None and second != first
    session.submit(2)
    assert session.submit("quit") is None
    assert session.summary.stopped == "quit"
    rows = data.preferences()
    assert len(rows) == 1 and rows[0].label == 0
    assert (rows[0].row_i, rows[0].col_i) == (second.row_i, second.col_i)
    with pytest.raises(CollectError, match="over"):
        session.submit(1)


def test_a_session_that_cannot_start_closes_its_log(data, cache, monkeypatch):
    from affordance_ros.learn.csvfiles import CsvAppender

    closed: list[bool] = []
    close = CsvAppender.close
    monkeypatch.setattr(CsvAppender, "close", lambda self: (closed.append(True), close(self)))
    features = data_features(data, cache, collect.split_images(data, "train"))
    sampler = RandomSampler(seed=0)
    monkeypatch.setattr(sampler, "next_pair", lambda _features: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        Session(data, features, sampler, "ann")
    assert closed == [True]


def test_bad_answers_and_settings_are_refused(data, cache):
    features = data_features(data, cache, collect.split_images(data, "train"))
    session = Session(data, features, RandomSampler(), "ann")
    with pytest.raises(CollectError, match="answer must be one of"):
        session.submit("3")
    with pytest.raises(CollectError, match="rater id"):
        Session(data, features, RandomSampler(), "a,b")
    with pytest.raises(CollectError, match="reserved"):
        start_session(data, cache, "sim_human", CollectOptions())
    with pytest.raises(RaterError, match="must start with 'sim_'"):
        start_session(data, cache, "alice", CollectOptions(pairs=3), rater=graded_rater())


def test_only_the_chosen_split_is_shown(data, cache):
    summary = simulate(data, cache, pairs=30, split="eval")
    assert summary.answered == 30
    assert {p.object_id for p in data.preferences()} == {"hammer_01"}
    (data.root / "object_split.csv").write_text("object_id,split\nmug_01,train\n")
    with pytest.raises(CollectError, match="no images of split 'eval'"):
        collect.split_images(data, "eval")


def test_two_simulated_raters_share_pairs(data, cache):
    simulate(data, cache, "sim_a", pairs=40)
    summary = simulate(data, cache, "sim_b", pairs=40, seed=1, overlap_from="sim_a",
                       overlap=15)
    assert summary.answered == 40
    a = {p.unordered_pair: p.prefers_smaller for p in data.preferences({"sim_a"})}
    b = {p.unordered_pair: p.prefers_smaller for p in data.preferences({"sim_b"})}
    shared = set(a) & set(b)
    assert len(shared) >= 15
    assert all(a[k] == b[k] for k in shared)        # no flips: the raters agree


def test_overlap_needs_the_other_raters_pairs(data, cache, monkeypatch):
    from affordance_ros.learn.csvfiles import CsvAppender

    closed: list[bool] = []
    close = CsvAppender.close
    monkeypatch.setattr(CsvAppender, "close", lambda self: (closed.append(True), close(self)))
    with pytest.raises(CollectError, match="'sim_z' has no pairs"):
        simulate(data, cache, "sim_b", pairs=5, overlap_from="sim_z")
    assert closed == [True]   # the log opened before the read is not left open


def test_simulated_labels_must_be_on_the_feature_grid(data, cache):
    rater = SimulatedRater({"images/mug_01_view0.png": np.ones((8, 8))})
    with pytest.raises(CollectError, match="8, 8"):
        start_session(data, cache, "sim_a", CollectOptions(pairs=3), rater=rater)


def test_cli_collect_simulated(data, tiny_dinov2_dir, capsys):
    argv = ["collect", str(data.root), "--simulate-from", str(data.labels_path),
            "--pairs", "25", "--flip", "0.2", "--rater-id", "sim_a", "--seed", "3",
            "--backbone", str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32",
            "--mode", "full", "--input-size", "224", "--sampler", "random"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "sim_a: 25 answers" in out and "flipped" in out
    assert cli.main(argv) == 0
    assert "resuming at query_index 25" in capsys.readouterr().out
    assert len(data.preferences({"sim_a"})) == 50


def test_cli_collect_errors_are_one_line(data, tiny_dinov2_dir, capsys):
    common = [str(data.root), "--backbone", str(tiny_dinov2_dir), "--device", "cpu",
              "--mode", "full", "--input-size", "224"]
    assert cli.main(["collect", *common, "--rater-id", "alice", "--simulate-from",
                     str(data.labels_path), "--pairs", "3"]) == 2
    assert "must start with 'sim_'" in capsys.readouterr().err
    assert cli.main(["collect", *common, "--rater-id", "sim_a", "--simulate-from",
                     str(data.labels_path)]) == 2
    assert "needs --pairs" in capsys.readouterr().err
    assert cli.main(["collect", *common, "--rater-id", "sim_a", "--simulate-from",
                     str(data.labels_path), "--pairs", "3", "--regimes", "1,x,1"]) == 2
    assert "--regimes" in capsys.readouterr().err


def test_a_row_cut_by_a_crash_is_dropped_and_the_session_resumes(data, cache):
    simulate(data, cache, pairs=3)
    with open(data.preferences_path, "a") as handle:
        handle.write("images/mug_01_view0.png,mug_01,3,4")        # killed mid-row
    rater = graded_rater()
    session = start_session(data, cache, "sim_a", CollectOptions(pairs=2), rater=rater)
    assert session.summary.resumed_from == 3
    collect.run(session, rater.answer)
    assert [p.query_index for p in data.preferences()] == [0, 1, 2, 3, 4]


def test_overlap_reads_the_preferences_after_a_crash_cut_row_is_dropped(data, cache):
    """--overlap-from reads the other rater's rows: the log is repaired before that read."""
    simulate(data, cache, "sim_a", pairs=6)
    earlier = data.preferences_path.read_text()
    with open(data.preferences_path, "a") as handle:
        handle.write("images/mug_01_view0.png,mug_01,3,4")        # killed mid-row
    summary = simulate(data, cache, "sim_b", pairs=4, seed=1, overlap_from="sim_a",
                       overlap=2)
    assert summary.answered == 4
    text = data.preferences_path.read_text()
    assert text.startswith(earlier) and "mug_01,3,4\n" not in text
    assert [p.query_index for p in data.preferences({"sim_a"})] == list(range(6))
    assert [p.query_index for p in data.preferences({"sim_b"})] == list(range(4))


def test_online_head_can_start_from_a_head_file_head(data, cache):
    import torch

    from affordance_ros.core.head import Head, HeadError, HeadInfo, ScoringHead

    module = ScoringHead(32)
    with torch.no_grad():
        module.net.weight.fill_(0.5)
    initial = Head(module, HeadInfo(backbone=cache.settings.spec, feature_dim=32))
    session = start_session(data, cache, "ann", CollectOptions(), initial)
    assert torch.equal(session.sampler.head.module.net.weight, module.net.weight)
    other = Head(module, HeadInfo(backbone="facebook/dinov2-base", feature_dim=32))
    with pytest.raises(HeadError, match="dinov2-base"):
        start_session(data, cache, "ann", CollectOptions(), other)


def _collect_argv(data, tiny_dinov2_dir, pairs="5"):
    return ["collect", str(data.root), "--simulate-from", str(data.labels_path),
            "--pairs", pairs, "--rater-id", "sim_a", "--backbone", str(tiny_dinov2_dir),
            "--device", "cpu", "--dtype", "float32", "--mode", "full", "--sampler", "random"]


def test_cli_collect_summary_says_what_was_skipped_and_why_it_ended(data, tiny_dinov2_dir,
                                                                    capsys):
    assert cli.main(_collect_argv(data, tiny_dinov2_dir, "25")) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("sim_a: 25 answers"))
    assert " pair(s) not written: ties or unlabelled patches; done: the 25 answers asked " \
           f"for -> {data.preferences_path}" in line


@pytest.mark.parametrize(("stopped", "simulated", "text"), (
    ("done", True, "4 answers, 2 pair(s) not written: ties or unlabelled patches; done: the "
                   "4 answers asked for"),
    ("quit", False, "4 answers, 2 pair(s) not written: skipped by the rater (k); ended by "
                    "quit (q)"),
    ("exhausted", True, "4 answers, 2 pair(s) not written: ties or unlabelled patches; gave "
                        "up after 6 pairs shown (50 per answer asked for)"),
    ("", False, "4 answers, 2 pair(s) not written: skipped by the rater (k); ended: the "
                "window was closed"),
))
def test_summary_describes_skips_and_the_end(stopped, simulated, text):
    summary = collect.Summary(shown=6, answered=4, skipped=2, stopped=stopped)
    assert summary.describe(simulated) == text
    assert collect.Summary(answered=3, stopped="done").describe(False) == \
        "3 answers, none skipped; done: the 3 answers asked for"


@pytest.mark.parametrize("which", ["labels", "preferences", "split"])
def test_cli_collect_non_utf8_csv_is_one_line(data, tiny_dinov2_dir, capsys, which):
    if which == "preferences":
        assert cli.main(_collect_argv(data, tiny_dinov2_dir)) == 0
        capsys.readouterr()
    path = {"labels": data.labels_path, "preferences": data.preferences_path,
            "split": data.split_path}[which]
    lines = path.read_bytes().split(b"\n")
    lines[2] = lines[2] + b"\xe9"     # a Latin-1 e-acute at the end of line 3
    path.write_bytes(b"\n".join(lines))
    assert cli.main(_collect_argv(data, tiny_dinov2_dir)) == 2
    assert capsys.readouterr().err == (f"affordance collect: error: {path}:3: bytes b'\\xe9' "
                                       "are not UTF-8 (save the file as UTF-8)\n")


def test_cli_collect_appends_to_a_csv_with_a_byte_order_mark(data, tiny_dinov2_dir, capsys):
    assert cli.main(_collect_argv(data, tiny_dinov2_dir)) == 0
    for path in (data.preferences_path, data.labels_path, data.split_path):
        path.write_bytes(codecs.BOM_UTF8 + path.read_bytes())
    assert cli.main(_collect_argv(data, tiny_dinov2_dir)) == 0
    assert "resuming at query_index 5" in capsys.readouterr().out
    assert [p.query_index for p in data.preferences({"sim_a"})] == list(range(10))


def test_cli_collect_simulated_cross_image_pairs_end_to_end(data, tiny_dinov2_dir, capsys):
    argv = ["collect", str(data.root), "--simulate-from", str(data.labels_path),
            "--pairs", "30", "--rater-id", "sim_a", "--cross-image", "0.5",
            "--backbone", str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32",
            "--mode", "full", "--input-size", "224", "--sampler", "random"]
    assert cli.main(argv) == 0
    assert "sim_a: 30 answers" in capsys.readouterr().out
    header = data.preferences_path.read_text().splitlines()[0]
    assert header.endswith(",pool_mean_uncertainty,image_path_j,object_id_j")
    rows = data.preferences({"sim_a"})
    crossing = [p for p in rows if p.image_j != p.image_path]
    assert crossing and len(crossing) < len(rows)
    assert all(p.object_j == data.object_id(p.image_j) for p in crossing)
    assert len({p.unordered_pair for p in rows}) == len(rows)
    assert cli.main(argv) == 0                    # resumes, replaying the cross pairs
    assert "resuming at query_index 30" in capsys.readouterr().out
    rows = data.preferences({"sim_a"})
    assert len(rows) == 60 and len({p.unordered_pair for p in rows}) == 60
    assert cli.main([*argv[:-10], "--cross-image", "1.5", *argv[-8:]]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cross-image share must be in [0, 1]" in err


@pytest.mark.parametrize("field, value", [("pool_size", 0), ("weights", (1.0, 2.0)),
                                          ("objectness_ratio", 0.0), ("online_steps", 0),
                                          ("online_lr", float("nan")), ("cross_share", 1.5)])
def test_collect_options_are_checked_when_made(field, value):
    with pytest.raises(SamplingError):
        CollectOptions(**{field: value})
    assert CollectOptions(weights=[1, 1, 2]).weights == (1.0, 1.0, 2.0)
