"""Tests for affordance_ros.learn.crossval: object folds, intervals, a whole run without
leakage, and the crossval command."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from annotation_data import graspable_block, image_names, make_data_dir

from affordance_ros.cli import main
from affordance_ros.core.images import write_png
from affordance_ros.core.pipeline import GraspSettings
from affordance_ros.learn import crossval
from affordance_ros.learn.cache import BackboneSettings, FeatureCache
from affordance_ros.learn.collect import CollectOptions
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.records import category_of
from affordance_ros.learn.training import SettingError, TrainConfig


def test_folds_hold_every_object_once_and_spread_each_category():
    objects = [f"{c}_{k:02d}" for c, n in (("mug", 7), ("knife", 5), ("pot", 1)) for k in
               range(n)]
    for seed in range(4):
        folds = crossval.object_folds(objects, 3, seed)
        flat = [o for fold in folds for o in fold]
        assert sorted(flat) == sorted(objects) and len(flat) == len(set(flat))
        assert max(map(len, folds)) - min(map(len, folds)) <= 1
        for category, n in (("mug", 7), ("knife", 5)):
            counts = [sum(category_of(o) == category for o in fold) for fold in folds]
            assert max(counts) - min(counts) <= 1 and sum(counts) == n
    assert crossval.object_folds(objects, 3, 1) == crossval.object_folds(objects, 3, 1)
    assert crossval.object_folds(objects, 3, 0) != crossval.object_folds(objects, 3, 1)
    with pytest.raises(crossval.CrossvalError, match="3 folds need at least 3 objects"):
        crossval.object_folds(["mug_01", "mug_02"], 3, 0)


@pytest.mark.parametrize(("df", "quantile"), ((1, 12.706205), (3, 3.182446), (10, 2.228139),
                                              (53, 2.005746), (1000, 1.962339)))
def test_t_quantile_matches_the_table(df, quantile):
    assert crossval.t_quantile(0.975, df) == pytest.approx(quantile, abs=2e-6)


def test_interval_by_hand():
    # mean 0.5, sd 0.57735, n 4: half width 3.182446 * 0.57735 / 2 = 0.918693
    got = crossval.mean_interval([0, 1, 0, 1, math.nan])
    assert got["n"] == 4 and got["mean"] == 0.5
    assert got["low"] == pytest.approx(0.5 - 0.918693, abs=1e-5)
    assert got["high"] == pytest.approx(0.5 + 0.918693, abs=1e-5)
    assert crossval.mean_interval([0.7, 0.7, 0.7]) == {"mean": pytest.approx(0.7),
                                                       "low": pytest.approx(0.7),
                                                       "high": pytest.approx(0.7), "n": 3}
    assert crossval.mean_interval([0.3]) == {"mean": 0.3, "low": 0.3, "high": 0.3, "n": 1}
    assert math.isnan(crossval.mean_interval([math.nan])["mean"])


def test_summary_averages_seeds_per_image_first_and_pairs_the_kinds():
    rows = []
    for seed, (a, b) in enumerate(((1.0, 0.0), (0.0, 0.0))):
        for kind, shift in (("linear", 0.0), ("context", 0.5)):
            for image, value in (("images/mug_01_view0.jpg", a), ("images/knife_01_view0.jpg",
                                                                  b)):
                rows.append({"seed": seed, "kind": kind, "image": image,
                             "category": image.split("/")[1].split("_")[0],
                             **{m: value + shift for m in crossval.METRICS}})
    summary = crossval.summarize(rows, ("linear", "context"), (0, 1))
    top1 = summary["kinds"]["linear"]["top1_hit"]
    # per image over the seeds: mug 0.5, knife 0.0 -> mean 0.25, sd 0.353553, t(1) 12.7062
    assert top1["mean"] == 0.25 and top1["n"] == 2 and top1["seed_means"] == [0.5, 0.0]
    assert top1["high"] == pytest.approx(0.25 + 12.706205 * 0.353553 / math.sqrt(2), abs=1e-4)
    diff = summary["differences"]["context"]["top1_hit"]
    assert diff == {"mean": 0.5, "low": 0.5, "high": 0.5, "n": 2}
    assert summary["categories"]["linear"]["mug"]["top1_hit"] == 0.5
    assert summary["categories"]["context"]["knife"]["n_images"] == 1



def test_the_tables_line_up_for_a_kind_name_longer_than_the_column():
    kinds = ("linear", "neighbour_depth")
    rows = [{"seed": 0, "kind": kind, "image": f"images/{name}_view0.jpg",
             "object": name, "category": name.split("_")[0],
             **{m: value for m in crossval.METRICS}}
            for kind in kinds for name, value in (("mug_01", 1.0), ("knife_01", 0.5))]
    plan = crossval.CrossvalPlan(folds=2, seeds=(0,), kinds=kinds)
    result = crossval.CrossvalResult(plan, rows, [],
                                     crossval.summarize(rows, kinds, (0,)))
    lines = crossval.format_crossval(result).splitlines()
    for title in ("Mean over the images", "Each seed's mean", "Difference from linear",
                  "Per category"):
        start = next(k for k, line in enumerate(lines) if line.startswith(title))
        table = lines[start + 1:]
        table = table[:table.index("")] if "" in table else table
        # every row of a table is as long as its first: the columns are at one place
        assert len({len(line) for line in table}) == 1, (title, table)
def test_a_plan_refuses_bad_settings_before_any_work():
    with pytest.raises(crossval.CrossvalError, match="folds 1"):
        crossval.CrossvalPlan(folds=1)
    with pytest.raises(crossval.CrossvalError, match="seeds"):
        crossval.CrossvalPlan(seeds=(1, 1))
    with pytest.raises(SettingError, match="kind 'conv'"):
        crossval.CrossvalPlan(kinds=("conv",))


def square_data(root, n_objects: int = 6) -> DataDir:
    """:func:`annotation_data.make_data_dir` of ``n_objects`` objects (mugs and knives, one
    view each) with each image's graspable block as its pixel region too."""
    objects = {f"{('mug', 'knife')[k % 2]}_{k:02d}": "train" for k in range(n_objects)}
    data = make_data_dir(root, objects, size=112, views=1)
    for k, image in enumerate(image_names(objects, views=1)):
        cells = np.kron(graspable_block(k), np.ones((7, 7), int))
        write_png(data.region_file(image), cells.astype(np.uint8) * 255)
    return data


def test_every_object_is_scored_once_per_seed_by_a_head_trained_without_it(tmp_path,
                                                                          tiny_dinov2_dir):
    data = square_data(tmp_path / "data")
    cache = FeatureCache(tmp_path / "cache", BackboneSettings(str(tiny_dinov2_dir), "float32",
                                                              "full", 224, "cpu"))
    # A tiny random backbone's objectness misses the square, so the active sampler would
    # show only ties: random pairs.
    plan = crossval.CrossvalPlan(folds=3, seeds=(0, 1), pairs=30, kinds=("linear", "context"),
                                 collect=CollectOptions(sampler="random"),
                                 train=TrainConfig(epochs=3))
    result = crossval.crossvalidate(data, cache, plan, GraspSettings(3, 0.0, 0.5, 0.08, 0.01),
                                    progress=False)
    objects = {data.object_id(i) for i in data.image_paths()}
    for seed in plan.seeds:
        for kind in plan.kinds:
            scored = [r["object"] for r in result.rows if r["seed"] == seed and
                      r["kind"] == kind]
            assert sorted(scored) == sorted(objects)
        folds = [f for f in result.folds if f["seed"] == seed]
        assert sorted(o for f in folds for o in f["eval_objects"]) == sorted(objects)
        for record in folds:
            assert record["answers"] == 30
            assert record["train_objects"] and \
                not set(record["train_objects"]) & set(record["eval_objects"])
    for row in result.rows:   # the head that scored a row never saw its object
        record = next(f for f in result.folds
                      if (f["seed"], f["fold"]) == (row["seed"], row["fold"]))
        assert row["object"] in record["eval_objects"]
        assert row["object"] not in record["train_objects"]
        assert set(crossval.METRICS) <= set(row)
    assert not any(record["answers_kept"] for record in result.folds)
    # A second run reads each fold's answers back: the same rows, nothing collected.
    again = crossval.crossvalidate(data, cache, replace(plan, kinds=("context",)),
                                   GraspSettings(3, 0.0, 0.5, 0.08, 0.01), progress=False)
    assert all(record["answers_kept"] for record in again.folds)
    assert json.dumps([r for r in result.rows if r["kind"] == "context"]) == \
        json.dumps(again.rows)   # (NaN axis_ok rows: compared as text)
    summary = result.summary
    assert summary["kinds"]["linear"]["top1_hit"]["n"] == len(objects)
    assert set(summary["differences"]) == {"context"}
    assert cache.computed == len(objects)   # one backbone pass per image
    table = crossval.format_crossval(result)
    assert "Object-level 3-fold cross-validation, seeds 0, 1: 6 images of 6 objects" in table
    assert "Difference from linear" in table and "  knife" in table


def test_crossval_command_prints_and_writes_json(tmp_path, tiny_dinov2_dir, capsys):
    data = square_data(tmp_path / "data", n_objects=4)
    out = tmp_path / "cv.json"
    assert main(["crossval", str(data.root), "--folds", "2", "--seeds", "1", "--pairs", "20",
                 "--head-kind", "mlp", "--head-kind", "neighbour", "--hidden", "4",
                 "--sampler", "random",
                 "--backbone",
                 str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32", "--json",
                 str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Object-level 2-fold cross-validation, seeds 0: 4 images" in printed
    report = json.loads(out.read_text())
    assert report["plan"]["kinds"] == ["mlp", "neighbour"] and len(report["images"]) == 8
    assert set(report["summary"]["kinds"]["neighbour"]) == set(crossval.METRICS)
    assert set(report["summary"]["differences"]) == {"neighbour"}


def test_crossval_command_errors_are_one_line(tmp_path, tiny_dinov2_dir, capsys):
    data = square_data(tmp_path / "data", n_objects=2)
    args = ["--backbone", str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32"]
    assert main(["crossval", str(data.root), "--folds", "3", *args]) == 2
    assert capsys.readouterr().err.strip().endswith("3 folds need at least 3 objects, got 2")
    assert main(["crossval", str(data.root), "--seeds", "0", *args]) == 2
    assert "--seeds 0: must be at least 1" in capsys.readouterr().err
    assert main(["crossval", str(data.root), "--weight-decay", "-1", *args]) == 2
    assert "--weight-decay -1.0: must be a number in [0, 1000]" in capsys.readouterr().err


def test_crossval_on_the_umd_dev_objects(umd_dir, tmp_path, tiny_dinov2_dir, capsys):
    """The 54 dev objects with a graspable region, two folds: each scored once, none by a
    head trained on it (a tiny random backbone: the wiring, not the figures)."""
    root = tmp_path / "umd"
    assert main(["import-umd", str(umd_dir), str(root), "--split", "auto"]) == 0
    out = tmp_path / "cv.json"
    assert main(["crossval", str(root), "--folds", "2", "--seeds", "1", "--pairs", "40",
                 "--sampler", "random", "--backbone", str(tiny_dinov2_dir), "--device", "cpu",
                 "--dtype", "float32", "--json", str(out)]) == 0
    assert "2-fold cross-validation, seeds 0: 54 images of 54 objects" in \
        capsys.readouterr().out
    report = json.loads(out.read_text())
    assert sorted(r["object"] for r in report["images"]) == \
        sorted({r["object"] for r in report["images"]}) and len(report["images"]) == 54
    for fold in report["folds"]:
        assert not set(fold["train_objects"]) & set(fold["eval_objects"])
    assert len(report["summary"]["categories"]["linear"]) == 15   # the 16 less bowls
