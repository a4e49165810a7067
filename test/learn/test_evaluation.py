"""Tests for affordance_ros.learn.evaluation and the import-umd / train / evaluate commands."""

from __future__ import annotations

import codecs
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from annotation_data import graspable_block, image_names, make_data_dir

from affordance_ros.cli import main
from affordance_ros.core.backbone import Features
from affordance_ros.core.geometry import plan_geometry
from affordance_ros.core.head import Head, HeadInfo, ScoringHead, load_head, save_head
from affordance_ros.core.images import write_png
from affordance_ros.learn import evaluation
from affordance_ros.learn.cache import BackboneSettings, FeatureCache, default_cache_dir
from affordance_ros.learn.csvfiles import (
    CROSS_COLUMNS,
    LABEL_COLUMNS,
    PREFERENCE_COLUMNS,
    SPLIT_COLUMNS,
    write_csv_atomic,
)
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.records import Preference
from affordance_ros.learn.training import TrainConfig, train_data_dir

KEYS = {
    "pairwise": {"baseline": {"accuracy", "bt_loss", "n"}, "head": {"accuracy", "bt_loss", "n"}},
    "patch": {split: {s: {"score_gap", "top5", "top10", "auroc", "n_images", "pooled_auroc",
                          "n_pooled_images"}
                      for s in ("baseline", "head")} for split in ("train", "eval", "overall")},
    "agreement": {"n_pairs", "raw", "kappa"},
}
CHECKS = {"checks": {"eval_objects_in_training", "partly_labelled"}}
PIXEL = {"pixel": {split: {s: {"top1_hit", "top1_within", "top5_hit", "pixel_auroc",
                               "axis_ok", "n_images", "n_axis"} for s in ("baseline", "head")}
                   for split in ("train", "eval", "overall")}}


def key_tree(report):
    return {k: key_tree(v) if isinstance(v, dict) and isinstance(next(iter(v.values())), dict)
            else set(v) for k, v in report.items()}


def designed(rng):
    """4x4 grids where feature 0 is the label and the norm is its opposite."""
    geo = plan_geometry(56, 56, "full", 56)
    images = {"images/mug_01_view0.jpg": "train", "images/knife_01_view0.jpg": "train",
              "images/mug_02_view0.jpg": "eval", "images/cup_01_view0.jpg": "eval"}
    grids, feats = {}, {}
    for image in images:
        grid = (rng.random((4, 4)) < 0.4).astype(int)
        grid[0, :2] = [1, 0]   # both classes present
        tokens = np.stack([grid.astype(np.float32), rng.normal(size=(4, 4))], -1)
        feats[image] = Features(tokens.astype(np.float32), np.zeros((4, 4), np.float32),
                                (1.0 - grid).astype(np.float32), geo)
        grid[3, 3] = -1   # an unlabelled patch, whatever its score
        grids[image] = grid
    module = ScoringHead(2)
    with torch.no_grad():
        module.net.weight.copy_(torch.tensor([[1.0, 0.0]]))
        module.net.bias.zero_()
    head = Head(module, HeadInfo("fake", 2, mode="full", input_size=56, grid=(4, 4)))
    return images, grids, feats, head


def pref(image, i, j, label, rater, q):
    return Preference(image, image.split("/")[1].rsplit("_", 1)[0], *i, *j, label, rater, q,
                      math.nan, math.nan)


def test_report_values_by_hand(rng):
    splits, grids, feats, head = designed(rng)
    mug = "images/mug_01_view0.jpg"
    # (0,0) is graspable, (0,1) is not: three answers agree with the labels, one does not
    prefs = [pref(mug, (0, 0), (0, 1), 1, "sim_a", 0), pref(mug, (0, 1), (0, 0), 0, "sim_a", 1),
             pref(mug, (0, 0), (0, 1), 1, "sim_b", 0), pref(mug, (0, 1), (0, 0), 1, "sim_b", 1)]
    report, per_image = evaluation.evaluate(prefs, grids, splits, feats, head)
    assert key_tree(report) == KEYS
    softplus = [math.log1p(math.exp(-1)), math.log1p(math.exp(1))]
    assert report["pairwise"]["head"] == {"accuracy": 0.75, "n": 4, "bt_loss": pytest.approx(
        (3 * softplus[0] + softplus[1]) / 4)}
    assert report["pairwise"]["baseline"]["accuracy"] == 0.25
    for split, n in (("train", 2), ("eval", 2), ("overall", 4)):
        h, b = report["patch"][split]["head"], report["patch"][split]["baseline"]
        assert h["n_images"] == b["n_images"] == n
        assert h["auroc"] == 1.0 and b["auroc"] == 0.0
        assert h["score_gap"] == pytest.approx(1.0) and b["score_gap"] == pytest.approx(-1.0)
        assert b["top5"] == 0.0
    expected_top5 = np.mean([min(5, (g == 1).sum()) / min(5, (g >= 0).sum())
                             for g in grids.values()])
    assert report["patch"]["overall"]["head"]["top5"] == pytest.approx(expected_top5)
    assert set(per_image["head"]) == set(splits)
    # both raters answered both orderings of the same unordered pair: the first answer of
    # each counts (a: i preferred, b: i preferred) -> one agreeing item
    assert report["agreement"]["n_pairs"] == 1 and report["agreement"]["raw"] == 1.0
    assert math.isnan(report["agreement"]["kappa"])   # a single item: chance agreement is 1


def test_agreement_kappa_over_shared_pairs():
    image = "images/mug_01_view0.jpg"
    cells = [((0, 0), (1, 1)), ((2, 2), (3, 3)), ((0, 1), (1, 0)), ((2, 0), (0, 2))]
    # codes "first-sorted patch preferred": a = 1,1,0,0; b = 1,0,0,0 -> p_o .75, p_e .5, k .5
    a = [pref(image, i, j, label, "sim_a", q) for q, ((i, j), label) in
         enumerate(zip(cells, (1, 1, 0, 0), strict=True))]
    b = [pref(image, j, i, label, "sim_b", q) for q, ((i, j), label) in   # shown swapped
         enumerate(zip(cells, (0, 1, 1, 1), strict=True))]
    solo = [pref(image, (3, 0), (0, 3), 1, "sim_c", 0)]
    agreement = evaluation.agreement_report(a + b + solo)
    assert agreement["n_pairs"] == 4
    assert agreement["raw"] == pytest.approx(0.75)
    assert agreement["kappa"] == pytest.approx(0.5)
    none = evaluation.agreement_report(a)
    assert none["n_pairs"] == 0 and math.isnan(none["raw"]) and math.isnan(none["kappa"])


def test_json_nulls_table_and_panels(rng, tmp_path):
    splits, grids, feats, head = designed(rng)
    report, per_image = evaluation.evaluate([], grids, splits, feats, head)
    path = evaluation.write_json(tmp_path / "out" / "report.json", report)
    loaded = json.loads(path.read_text())
    assert loaded["pairwise"]["head"] == {"accuracy": None, "bt_loss": None, "n": 0}
    assert loaded["agreement"] == {"n_pairs": 0, "raw": None, "kappa": None}
    assert [p.name for p in path.parent.iterdir()] == ["report.json"]
    table = evaluation.format_report(report)
    assert "Pairwise preferences (0 pairs)" in table
    assert "  eval     head                      2   1.000" in table

    data = DataDir(tmp_path / "data", grid=(4, 4))
    for image in splits:
        write_png(data.image_file(image), rng.integers(0, 255, (56, 56, 3), dtype=np.uint8))
    written = evaluation.write_panels(data, splits, feats, head, tmp_path / "vis", per_image,
                                      progress=False)
    names = sorted(p.relative_to(tmp_path / "vis").as_posix() for p in written)
    assert names == ["composite.png", "eval/cup_01_view0.png", "eval/mug_02_view0.png",
                     "train/knife_01_view0.png", "train/mug_01_view0.png"]
    assert all(p.stat().st_size > 1000 for p in written)


def test_panels_draw_each_scorer_as_the_node_does(rng, tmp_path):
    """evaluate --vis shows what the node, replay and heatmap show: each scorer's refined
    heatmap with the grasps of its pixel picks (panels.scorer_overlay), not patch-centre
    picks on the unrefined map."""
    from affordance_ros.core.images import panel, read_rgb
    from affordance_ros.core.panels import scorer_overlay
    from affordance_ros.core.pipeline import GraspSettings

    splits, _, feats, head = designed(rng)
    data = DataDir(tmp_path / "data", grid=(4, 4))
    for image in splits:
        write_png(data.image_file(image), rng.integers(0, 255, (56, 56, 3), dtype=np.uint8))
    settings = GraspSettings(3, 4.0, 0.5, 0.08, 0.01)
    evaluation.write_panels(data, splits, feats, head, tmp_path / "vis", settings=settings,
                            alpha=0.6, progress=False)
    for image, split in splits.items():
        rgb = read_rgb(data.image_file(image))
        tiles = [rgb, *(scorer_overlay(rgb, feats[image].geometry, scorer(feats[image]),
                                       settings, 0.6)
                        for scorer in evaluation.scorers_for(head).values())]
        expected = panel(tiles, ["RGB", "DINO-norm baseline", "head"])
        got = read_rgb(tmp_path / "vis" / split / f"{image.split('/')[1][:-4]}.png")
        np.testing.assert_array_equal(got, expected)


def test_pixel_metrics_score_the_picks_the_frame_path_makes(rng, tmp_path):
    """The designed head's grid is the label grid, the baseline's its opposite: on flat
    frames the head's best pixels lie in the graspable cells' region, the baseline's outside
    it; an image without a region file is left out."""
    from affordance_ros.core.pipeline import GraspSettings

    splits, grids, feats, head = designed(rng)
    data = DataDir(tmp_path / "data", grid=(4, 4))
    for image in splits:
        write_png(data.image_file(image), np.full((56, 56, 3), 128, np.uint8))
        cells = np.kron(feats[image].tokens[..., 0], np.ones((14, 14))) > 0.5
        write_png(data.region_file(image), cells.astype(np.uint8) * 255)
    data.region_file("images/cup_01_view0.jpg").unlink()
    settings = GraspSettings(5, 3.0, 0.5, 0.08, 0.01)
    pixel = evaluation.pixel_report(data, splits, feats, evaluation.scorers_for(head),
                                    settings, progress=False)
    assert [pixel[s]["head"]["n_images"] for s in ("train", "eval", "overall")] == [2, 1, 3]
    overall = pixel["overall"]
    assert overall["head"]["top1_hit"] == 1.0 and overall["baseline"]["top1_hit"] == 0.0
    assert overall["head"]["pixel_auroc"] > 0.9 > 0.1 > overall["baseline"]["pixel_auroc"]
    assert 0.0 < overall["head"]["top5_hit"] <= 1.0
    assert overall["head"]["n_axis"] <= 3
    table = evaluation.format_report({**evaluation.evaluate([], grids, splits, feats,
                                                            head)[0], "pixel": pixel})
    assert "  overall  head                      3   1.000" in table


def synthetic_data_dir(root, rng, n_objects=6):
    """Images with a bright square on a dark ground; the square's patches are graspable."""
    data = DataDir(root)
    labels, prefs, split_rows = [], [], []
    for k in range(n_objects):
        object_id = f"{('mug', 'knife')[k % 2]}_{k:02d}"
        image = f"images/{object_id}_view0.jpg"
        split = "eval" if k % 3 == 2 else "train"
        split_rows.append({"object_id": object_id, "split": split})
        rgb = rng.integers(0, 40, (112, 112, 3), dtype=np.uint8)
        top, left = rng.integers(0, 56, 2)
        rgb[top:top + 42, left:left + 42] = (230, 200, 60)
        write_png(data.image_file(image), rgb)
        region = np.zeros((112, 112), np.uint8)
        region[top:top + 42, left:left + 42] = 255
        write_png(data.region_file(image), region)
        grid = np.zeros((16, 16), int)
        grid[round(top / 7):round((top + 42) / 7), round(left / 7):round((left + 42) / 7)] = 1
        labels += [dict(image_path=image, object_id=object_id, split=split, row=r, col=c,
                        label=int(grid[r, c]), rater_id="umd_gt")
                   for r in range(16) for c in range(16)]
        if split == "train":
            pos, neg = np.argwhere(grid == 1), np.argwhere(grid == 0)
            for q in range(40):
                i, j = pos[rng.integers(len(pos))], neg[rng.integers(len(neg))]
                if q % 2:
                    i, j = j, i
                prefs.append(pref(image, tuple(i), tuple(j), int(q % 2 == 0), "sim_a",
                                  len(prefs)))
    write_csv_atomic(data.split_path, SPLIT_COLUMNS, split_rows)
    write_csv_atomic(data.labels_path, LABEL_COLUMNS, labels)
    write_csv_atomic(data.preferences_path, PREFERENCE_COLUMNS, prefs)
    return data


def test_train_and_evaluate_commands(tmp_path, rng, tiny_dinov2_dir, capsys):
    data = synthetic_data_dir(tmp_path / "data", rng)
    backbone = ["--backbone", str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32"]
    head_path = tmp_path / "head.safetensors"
    assert main(["train", str(data.root), *backbone, "--mode", "full", "--epochs", "20",
                 "--kind", "mlp", "--hidden", "8", "-o", str(head_path)]) == 0
    out = capsys.readouterr().out
    assert "mlp head on 160 pairs (16 held out) of sim_a: best epoch" in out
    head = load_head(head_path)
    assert head.info.kind == "mlp" and head.info.backbone == str(tiny_dinov2_dir)
    assert head.info.grid == (16, 16) and head.info.training["n_pairs"] == 160
    assert head.info.training["raters"] == ["sim_a"] and head.info.training["epochs"] == 20

    report_path, vis = tmp_path / "r.json", tmp_path / "vis"
    assert main(["evaluate", str(data.root), "--head", str(head_path), "--device", "cpu",
                 "--json", str(report_path), "--vis", str(vis)]) == 0
    out = capsys.readouterr().out
    assert "Pairwise preferences (160 pairs)" in out and "Inter-rater agreement" in out
    report = json.loads(report_path.read_text())
    own = KEYS | CHECKS | PIXEL
    assert key_tree(report) == own | {"tasks": {"graspable": own}}
    assert report["checks"] == {"eval_objects_in_training": [], "partly_labelled": []}
    assert report["patch"]["train"]["head"]["n_images"] == 4
    assert report["patch"]["eval"]["head"]["n_images"] == 2
    assert [report["pixel"][s]["head"]["n_images"] for s in ("train", "eval", "overall")] == \
        [4, 2, 6]
    assert all(0 <= report["pixel"][s][k]["pixel_auroc"] <= 1 for s in ("train", "eval")
               for k in ("baseline", "head"))
    assert "Pixel picks against the graspable regions" in out
    assert 0 <= report["pairwise"]["head"]["accuracy"] <= 1
    # A --prefs that is not there is an error, not an evaluation without preferences.
    assert main(["evaluate", str(data.root), "--head", str(head_path), "--device", "cpu",
                 "--prefs", str(tmp_path / "typo.csv")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("affordance evaluate: error: ") and "typo.csv: no such file" in err \
        and err.count("\n") == 1
    # So is --raters of whom there is no answer (it gave an empty pairwise table)
    assert main(["evaluate", str(data.root), "--head", str(head_path), "--device", "cpu",
                 "--raters", "nobody"]) == 2
    assert "preferences_train.csv: no preferences of rater(s) nobody" in \
        capsys.readouterr().err
    assert len(list((vis / "train").glob("*.png"))) == 4 and (vis / "composite.png").is_file()
    cached = len(list((data.root / ".cache" / "features").rglob("*.npz")))
    assert cached == 6   # train cached 4, evaluate added only the 2 eval images


def test_evaluate_without_a_head_evaluates_the_shipped_one(tmp_path, rng, capsys):
    from affordance_ros.core.default_head import SHIPPED_HEAD

    data = synthetic_data_dir(tmp_path / "data", rng)
    data.record_preprocessing("full", 224)   # the shipped head's
    report_path = tmp_path / "r.json"
    assert main(["evaluate", str(data.root), "--device", "cpu", "--json",
                 str(report_path)]) == 0
    assert f"head: shipped head {SHIPPED_HEAD}" in capsys.readouterr().out
    report = json.loads(report_path.read_text())
    assert report["patch"]["eval"]["head"]["n_images"] == 2
    assert main(["evaluate", str(data.root), "--head", "baseline"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "always reports the DINO-norm baseline" in err


def test_command_errors_are_one_line(tmp_path, rng, tiny_dinov2_dir, capsys):
    data = synthetic_data_dir(tmp_path / "data", rng, n_objects=2)
    args = ["--backbone", str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32"]
    assert main(["train", str(data.root), *args, "--raters", "nobody"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("affordance train: error: ") and "no preferences of rater(s) nobody" \
        in err and err.count("\n") == 1
    assert main(["evaluate", str(data.root), "--head", str(tmp_path / "none.safetensors")]) == 2
    assert "no such head file" in capsys.readouterr().err
    data.record_preprocessing("crop", 224)
    assert main(["train", str(data.root), *args, "--mode", "full"]) == 2
    assert "annotated with crop 224px, not full 224px" in capsys.readouterr().err
    assert main(["import-umd", str(tmp_path / "nope"), str(tmp_path / "d"), "--split",
                 "auto"]) == 2
    assert "no such directory" in capsys.readouterr().err


def test_real_umd_smoke(umd_dir, tmp_path, rng, tiny_dinov2_dir, capsys):
    root = tmp_path / "umd"
    assert main(["import-umd", str(umd_dir), str(root), "--split", "auto"]) == 0
    assert "imported 54 objects (38 train, 16 eval)" in capsys.readouterr().out
    data = DataDir(root)
    prefs = []
    for image in data.image_paths():
        grid = data.label_grid(image)
        if data.split_of(image) != "train":
            continue
        pos, neg = np.argwhere(grid == 1), np.argwhere(grid == 0)
        for _ in range(5):
            i, j = pos[rng.integers(len(pos))], neg[rng.integers(len(neg))]
            prefs.append(pref(image, tuple(i), tuple(j), 1, "sim_a", len(prefs)))
    write_csv_atomic(data.preferences_path, PREFERENCE_COLUMNS, prefs)
    head_path = tmp_path / "h.safetensors"
    assert main(["train", str(root), "--backbone", str(tiny_dinov2_dir), "--device", "cpu",
                 "--dtype", "float32", "--epochs", "5", "-o", str(head_path)]) == 0
    assert main(["evaluate", str(root), "--head", str(head_path), "--device", "cpu",
                 "--json", str(tmp_path / "r.json")]) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["pairwise"]["head"]["n"] == 190
    assert report["patch"]["eval"]["head"]["n_images"] == 16
    assert all(0 <= report["patch"][s][k]["auroc"] <= 1 for s in ("train", "eval", "overall")
               for k in ("baseline", "head"))


# -- what a head was trained on, and labels cut short ------------------------------------------
def block_prefs(images, rater, per_image=6):
    """``per_image`` pairs per image of annotation_data: a block patch against a background
    one, answered by the block."""
    rows = []
    for image in images:
        k = image_names().index(image)
        pos, neg = np.argwhere(graspable_block(k) == 1), np.argwhere(graspable_block(k) == 0)
        for q in range(per_image):
            rows.append(pref(image, tuple(pos[q]), tuple(neg[-1 - q]), 1, rater, len(rows)))
    return rows


@pytest.fixture
def two_split_data(tmp_path):
    """annotation_data's dir (mug_01, knife_01 train; hammer_01 eval) with pairs of rater
    sim_z on all six images and of sim_e on the eval images only."""
    data = make_data_dir(tmp_path / "data")
    evals = [i for i in image_names() if i.startswith("images/hammer_01")]
    rows = block_prefs(image_names(), "sim_z") + block_prefs(evals, "sim_e")
    write_csv_atomic(data.preferences_path, PREFERENCE_COLUMNS, rows)
    return data


def tiny_args(tiny_dinov2_dir):
    return ["--backbone", str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32",
            "--mode", "full"]


def test_train_leaves_out_eval_objects_and_evaluate_says_when_it_did_not(
        two_split_data, tmp_path, tiny_dinov2_dir, capsys):
    data, head_path = two_split_data, tmp_path / "h.safetensors"
    train = ["train", str(data.root), *tiny_args(tiny_dinov2_dir), "--epochs", "2",
             "--raters", "sim_z", "-o", str(head_path)]
    evaluate = ["evaluate", str(data.root), "--head", str(head_path), "--device", "cpu"]
    assert main(train) == 0
    captured = capsys.readouterr()
    assert "affordance: warning: left out 12 pair(s) on 1 eval object(s) (hammer_01) so the " \
           "eval split stays held out; --include-eval-objects trains on them" in captured.err
    assert "linear head on 24 pairs" in captured.out
    training = load_head(head_path).info.training
    assert training["objects"] == {"knife_01": "train", "mug_01": "train"}
    assert training["eval_pairs_left_out"] == 12
    assert main(evaluate) == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.out + captured.err

    assert main([*train, "--include-eval-objects"]) == 0
    assert "left out" not in capsys.readouterr().err
    assert load_head(head_path).info.training["objects"]["hammer_01"] == "eval"
    assert main([*evaluate, "--json", str(tmp_path / "r.json")]) == 0
    captured = capsys.readouterr()
    said = "the head was trained on pairs of 1 eval object(s) (hammer_01): the eval split is " \
           "NOT held out"
    assert f"warning: {said}" in captured.out and f"affordance: warning: {said}" in captured.err
    checks = json.loads((tmp_path / "r.json").read_text())["checks"]
    assert checks == {"eval_objects_in_training": ["hammer_01"], "partly_labelled": []}


def test_an_object_moved_to_eval_after_training_is_reported(two_split_data, tmp_path,
                                                             tiny_dinov2_dir, capsys):
    data, head_path = two_split_data, tmp_path / "h.safetensors"
    assert main(["train", str(data.root), *tiny_args(tiny_dinov2_dir), "--epochs", "2",
                 "-o", str(head_path)]) == 0
    write_csv_atomic(data.split_path, SPLIT_COLUMNS, [
        {"object_id": "mug_01", "split": "eval"}, {"object_id": "knife_01", "split": "train"},
        {"object_id": "hammer_01", "split": "eval"}])
    data.labels_path.unlink()   # its splits would disagree with the new object_split.csv
    assert main(["evaluate", str(data.root), "--head", str(head_path), "--device", "cpu"]) == 0
    assert "eval object(s) (mug_01): the eval split is NOT held out" in capsys.readouterr().err


def test_train_refuses_when_every_pair_is_on_eval_objects(two_split_data, tiny_dinov2_dir,
                                                          capsys):
    assert main(["train", str(two_split_data.root), *tiny_args(tiny_dinov2_dir),
                 "--raters", "sim_e"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "all 12 preferences of rater(s) sim_e are on eval " \
        "objects (hammer_01)" in err and "--include-eval-objects" in err


def test_evaluate_says_when_the_head_does_not_record_its_objects(two_split_data, tmp_path,
                                                                 tiny_dinov2_dir, capsys):
    head_path = tmp_path / "h.safetensors"
    assert main(["train", str(two_split_data.root), *tiny_args(tiny_dinov2_dir), "--epochs",
                 "2", "-o", str(head_path)]) == 0
    head = load_head(head_path)
    del head.info.training["objects"]   # as heads written before they recorded them
    save_head(head, head_path)
    assert main(["evaluate", str(two_split_data.root), "--head", str(head_path),
                 "--device", "cpu"]) == 0
    assert "does not record the objects it was trained on" in capsys.readouterr().err


def test_a_partly_labelled_image_is_named_with_its_count(two_split_data, tmp_path,
                                                         tiny_dinov2_dir, capsys):
    data, head_path = two_split_data, tmp_path / "h.safetensors"
    assert main(["train", str(data.root), *tiny_args(tiny_dinov2_dir), "--epochs", "2",
                 "-o", str(head_path)]) == 0
    lines = data.labels_path.read_text().splitlines(keepends=True)
    data.labels_path.write_text("".join(lines[:-50]))   # a cut file: the last image short
    assert main(["evaluate", str(data.root), "--head", str(head_path), "--device", "cpu",
                 "--json", str(tmp_path / "r.json")]) == 0
    said = "1 image(s) only partly labelled, their metrics use the labelled patches only (a " \
           "cut or edited labels file?): images/hammer_01_view1.png (gt: 206 of 256 patches)"
    assert f"affordance: warning: {said}" in capsys.readouterr().err
    checks = json.loads((tmp_path / "r.json").read_text())["checks"]
    assert checks["partly_labelled"] == [{"image": "images/hammer_01_view1.png",
                                          "rater_id": "gt", "labelled": 206, "patches": 256}]


@pytest.mark.parametrize("command", ["train", "evaluate"])
def test_non_utf8_csv_is_one_line_naming_file_and_line(two_split_data, tmp_path,
                                                       tiny_dinov2_dir, capsys, command):
    data, head_path = two_split_data, tmp_path / "h.safetensors"
    assert main(["train", str(data.root), *tiny_args(tiny_dinov2_dir), "--epochs", "2",
                 "-o", str(head_path)]) == 0
    capsys.readouterr()
    text = data.preferences_path.read_bytes().split(b"\n")
    text[3] = text[3].replace(b"sim_z", b"sim_\xe9")    # one Latin-1 e-acute
    data.preferences_path.write_bytes(b"\n".join(text))
    argv = {"train": ["train", str(data.root), *tiny_args(tiny_dinov2_dir), "-o",
                      str(head_path)],
            "evaluate": ["evaluate", str(data.root), "--head", str(head_path),
                         "--device", "cpu"]}[command]
    assert main(argv) == 2
    assert capsys.readouterr().err == (f"affordance {command}: error: {data.preferences_path}:4:"
                                       " bytes b'\\xe9' are not UTF-8 (save the file as UTF-8)\n")


def test_csvs_with_a_byte_order_mark_are_read(two_split_data, tmp_path, tiny_dinov2_dir):
    data, head_path = two_split_data, tmp_path / "h.safetensors"
    for path in (data.preferences_path, data.labels_path, data.split_path):
        path.write_bytes(codecs.BOM_UTF8 + path.read_bytes())   # as spreadsheets save them
    assert main(["train", str(data.root), *tiny_args(tiny_dinov2_dir), "--epochs", "2",
                 "-o", str(head_path)]) == 0
    assert main(["evaluate", str(data.root), "--head", str(head_path), "--device", "cpu"]) == 0


def test_the_head_records_the_dtype_auto_became(two_split_data, tiny_dinov2_dir):
    settings = BackboneSettings(str(tiny_dinov2_dir), "auto", "full", 224, "cpu")
    cache = FeatureCache(default_cache_dir(two_split_data), settings)
    head, _ = train_data_dir(two_split_data, cache, TrainConfig(epochs=1), progress=False)
    assert head.info.training["dtype"] == cache.backbone.dtype_name
    assert head.info.training["engine"] == cache.backbone.engine_name
    assert head.info.training["dtype"] in ("float32", "bfloat16", "int8")
    cached = FeatureCache(default_cache_dir(two_split_data), settings)   # every image cached
    again, _ = train_data_dir(two_split_data, cached, TrainConfig(epochs=1), progress=False)
    assert cached.computed == 0 and again.info.training["dtype"] == head.info.training["dtype"]


# -- task heads ----------------------------------------------------------------------------------
def _stored(path) -> tuple[dict[str, bytes], dict[str, dict]]:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as handle:
        tensors = {k: handle.get_tensor(k).numpy().tobytes() for k in handle.keys()}
        meta = json.loads(handle.metadata()["affordance"])
    return tensors, {task["name"]: task for task in meta.get("tasks", [])}


def test_train_adds_a_task_to_an_old_head_file_and_replaces_one(two_split_data, tmp_path,
                                                                tiny_dinov2_dir, capsys):
    from safetensors.torch import save_file

    data, head_path = two_split_data, tmp_path / "h.safetensors"
    weight = torch.from_numpy(np.random.default_rng(1).normal(size=(1, 32)).astype(np.float32))
    old = {"backbone": str(tiny_dinov2_dir), "feature_dim": 32, "kind": "linear", "hidden": 0,
           "mode": "full", "input_size": 224, "grid": [16, 16], "training": {"n_pairs": 7},
           "format_version": 1}   # a head file from before tasks
    save_file({"net.weight": weight, "net.bias": torch.zeros(1)}, str(head_path),
              metadata={"affordance": json.dumps(old)})
    train = ["train", str(data.root), *tiny_args(tiny_dinov2_dir), "--epochs", "2", "-o",
             str(head_path)]
    assert main([*train, "--task", "cut"]) == 0
    assert "(task cut; the file's tasks: graspable, cut)" in capsys.readouterr().out
    tensors, entries = _stored(head_path)
    assert tensors["graspable.net.weight"] == weight.numpy().tobytes()
    assert entries["graspable"]["training"] == {"n_pairs": 7}
    assert entries["cut"]["question"] == "Which region looks better to cut with?"
    assert main(train) == 0   # the directory's task, graspable, replaces the old head
    after, after_entries = _stored(head_path)
    assert {k: v for k, v in after.items() if k.startswith("cut.")} == \
        {k: v for k, v in tensors.items() if k.startswith("cut.")}
    assert after_entries["cut"] == entries["cut"]
    assert after["graspable.net.weight"] != tensors["graspable.net.weight"]
    assert load_head(head_path).info.training["raters"] == ["sim_z"]


def test_train_refuses_another_task_or_a_file_it_cannot_join_before_the_work(
        two_split_data, tmp_path, tiny_dinov2_dir, capsys):
    data, head_path = two_split_data, tmp_path / "h.safetensors"
    cache = tmp_path / "cache"
    train = ["train", str(data.root), *tiny_args(tiny_dinov2_dir), "--epochs", "2",
             "--cache-dir", str(cache), "-o", str(head_path)]
    save_head(Head(ScoringHead(32), HeadInfo("embedded", 32, mode="full", task="cut")),
              head_path)
    before = head_path.read_bytes()
    assert main(train) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{head_path}: task 'graspable' has backbone " \
        f"'{tiny_dinov2_dir}', task 'cut' has 'embedded'" in err
    assert head_path.read_bytes() == before and not cache.exists()
    data.task_path.write_text('{"task": "cut"}')
    assert main([*train, "--task", "scoop"]) == 2
    assert capsys.readouterr().err == (f"affordance train: error: {data.task_path}: the data "
                                       "is of the task 'cut', not 'scoop'\n")
    assert main([*train, "--task", "Cut"]) == 2
    assert "is not a task name" in capsys.readouterr().err


def test_pooled_auroc_counts_the_images_without_the_affordance(rng):
    geo = plan_geometry(28, 28, "full", 28)
    grids = {"images/knife_01_view0.jpg": np.array([[1, 0], [0, -1]]),
             "images/mug_01_view0.jpg": np.array([[0, 0], [0, 0]])}   # no affordance
    head_scores = {"images/knife_01_view0.jpg": [[2.0, 1.0], [0.5, 9.0]],
                   "images/mug_01_view0.jpg": [[3.0, 0.0], [0.0, 0.0]]}
    feats = {image: Features(np.array(s, np.float32)[..., None], np.zeros((2, 2), np.float32),
                             np.zeros((2, 2), np.float32), geo)
             for image, s in head_scores.items()}
    module = ScoringHead(1)
    with torch.no_grad():
        module.net.weight.fill_(1.0)
        module.net.bias.zero_()
    head = Head(module, HeadInfo("fake", 1, mode="full", input_size=28, grid=(2, 2),
                                 task="cut"))
    splits = dict.fromkeys(grids, "eval")
    report, per_image = evaluation.evaluate([], grids, splits, feats, head)
    row = report["patch"]["eval"]["head"]
    assert row["n_images"] == 1 and row["n_pooled_images"] == 2
    assert row["auroc"] == 1.0 and row["top5"] == pytest.approx(1 / 3)   # the knife alone
    # pooled: the knife's positive (2) ranks above 1, 0.5, 0, 0, 0 and below the mug's 3
    assert row["pooled_auroc"] == pytest.approx(5 / 6)
    assert math.isnan(per_image["head"]["images/mug_01_view0.jpg"]["auroc"])
    assert math.isnan(report["patch"]["train"]["head"]["pooled_auroc"])
    assert report["patch"]["train"]["head"]["n_pooled_images"] == 0


def test_evaluate_reports_every_task_of_a_head_file(two_split_data, tmp_path, tiny_dinov2_dir,
                                                    capsys):
    import shutil

    data, head_path = two_split_data, tmp_path / "h.safetensors"
    cut = DataDir(shutil.copytree(data.root, tmp_path / "cut"))
    cut.task_path.write_text('{"task": "cut"}')
    train = ["train", *tiny_args(tiny_dinov2_dir), "--epochs", "2", "-o", str(head_path)]
    assert main([*train[:1], str(data.root), *train[1:]]) == 0
    assert main([*train[:1], str(cut.root), *train[1:]]) == 0
    report_path, vis = tmp_path / "r.json", tmp_path / "vis"
    evaluate = ["evaluate", "--head", str(head_path), "--device", "cpu"]
    assert main([*evaluate, str(data.root), str(cut.root), "--json", str(report_path),
                 "--vis", str(vis)]) == 0
    out = capsys.readouterr().out
    assert "Task graspable\nPairwise preferences" in out and "Task cut\nPairwise" in out
    assert "Tasks (mean over the images with the affordance; pooled AUROC over every " \
           "labelled image)" in out
    assert "  cut          eval     head                      2      2 " in out
    report = json.loads(report_path.read_text())
    assert list(report["tasks"]) == ["graspable", "cut"]
    for task in ("graspable", "cut"):
        rows = report["tasks"][task]["patch"]
        assert set(rows) == {"train", "eval", "overall"}
        assert set(rows["eval"]) == {"baseline", "head"}
        assert 0 <= rows["eval"]["head"]["pooled_auroc"] <= 1
    assert report["patch"] == report["tasks"]["graspable"]["patch"]   # as before tasks
    assert {p.parent.parent.name for p in vis.rglob("*.png") if p.name != "composite.png"} == \
        {"graspable", "cut"}

    for argv, said in (
            ([str(cut.root), "--task", "cut", "--task", "cut"],
             "--task: give one per DATA_DIR (1 DATA_DIR(s), 2 --task)"),
            ([str(cut.root), str(cut.root)], f"{cut.root} and {cut.root} are both of the task "
                                             "'cut'"),
            ([str(data.root), "--task", "pound"], f"{head_path}: no task 'pound' (its tasks: "
                                                  "graspable, cut)"),
            ([str(cut.root), "--task", "graspable"], f"{cut.task_path}: the data is of the task "
                                                     "'cut', not 'graspable'")):
        assert main([*evaluate, *argv]) == 2
        assert capsys.readouterr().err == f"affordance evaluate: error: {said}\n"


def test_train_leaves_out_a_cross_image_pair_whose_patch_j_is_on_an_eval_object(
        two_split_data, tmp_path, tiny_dinov2_dir, capsys):
    """Patch i on an object the split file does not name, patch j on an eval object: the
    reader cannot tell the pair crosses the splits, training still leaves it out."""
    data = two_split_data
    write_csv_atomic(data.split_path, SPLIT_COLUMNS, [
        {"object_id": "knife_01", "split": "train"}, {"object_id": "hammer_01", "split": "eval"}])
    data.labels_path.unlink()   # its splits name mug_01
    mug, hammer = "images/mug_01_view0.png", "images/hammer_01_view0.png"
    assert {mug, hammer} <= set(image_names())
    rows = block_prefs([i for i in image_names() if i.startswith("images/knife_01")], "sim_z")
    rows += [replace(pref(mug, (0, 0), (1, 1), 1, "sim_x", q), image_path_j=hammer,
                     object_id_j="hammer_01") for q in range(3)]
    write_csv_atomic(data.preferences_path, PREFERENCE_COLUMNS + CROSS_COLUMNS, rows)
    head_path = tmp_path / "h.safetensors"
    assert main(["train", str(data.root), *tiny_args(tiny_dinov2_dir), "--epochs", "2",
                 "-o", str(head_path)]) == 0
    assert "left out 3 pair(s) on 1 eval object(s) (hammer_01)" in capsys.readouterr().err
    assert load_head(head_path).info.training["eval_pairs_left_out"] == 3


def test_degenerate_data_is_warned_about_with_what_would_fix_it(tmp_path, rng,
                                                                tiny_dinov2_dir, capsys):
    """train on 1 pair (was: 'best epoch 100/100' with 0 held out, no word) and evaluate
    without labels or regions (was: all-n/a tables, exit 0, no warning) say so on stderr,
    with what would make the figures mean something."""
    data = synthetic_data_dir(tmp_path / "data", rng, n_objects=3)
    one = tmp_path / "one.csv"
    one.write_text("\n".join(data.preferences_path.read_text().splitlines()[:2]) + "\n")
    backbone = ["--backbone", str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32"]
    head_path = tmp_path / "head.safetensors"
    assert main(["train", str(data.root), *backbone, "--mode", "full", "--epochs", "3",
                 "--prefs", str(one), "-o", str(head_path)]) == 0
    out, err = capsys.readouterr()
    assert "linear head on 1 pairs (0 held out) of sim_a: 3 epochs, none held out" in out
    assert "affordance: warning: no pair held out of 1: the head is the last epoch's" in err
    assert "from 6 pairs on, --val-fraction 0.1 holds some out" in err
    data.labels_path.unlink()
    for region in (data.root / "regions").iterdir():
        region.unlink()
    assert main(["evaluate", str(data.root), "--head", str(head_path), "--device", "cpu"]) == 0
    err = capsys.readouterr().err
    assert "affordance: warning: no labelled images: the patch and pixel tables are n/a " \
           "(paint patch labels with affordance paint, or import labelled images" in err
    assert "no preferences" not in err


def test_train_head_kind_context_and_evaluate_it(tmp_path, rng, tiny_dinov2_dir, capsys):
    data = synthetic_data_dir(tmp_path / "data", rng)
    backbone = ["--backbone", str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32"]
    head_path = tmp_path / "head.safetensors"
    assert main(["train", str(data.root), *backbone, "--mode", "full", "--epochs", "5",
                 "--head-kind", "context", "-o", str(head_path)]) == 0
    assert "context head on 160 pairs" in capsys.readouterr().out
    head = load_head(head_path)
    assert head.info.kind == "context" and "mean3" in head.info.inputs
    report_path = tmp_path / "r.json"
    assert main(["evaluate", str(data.root), "--head", str(head_path), "--device", "cpu",
                 "--json", str(report_path)]) == 0
    out = capsys.readouterr().out
    report = json.loads(report_path.read_text())
    assert 0 <= report["pixel"]["overall"]["head"]["top1_within"] <= 1
    assert report["pixel"]["overall"]["head"]["top1_hit"] <= \
        report["pixel"]["overall"]["head"]["top1_within"]
    assert "within" in out


def test_evaluate_scores_a_head_on_another_engines_features_too(tmp_path, rng, tiny_dinov2_dir,
                                                                capsys):
    data = synthetic_data_dir(tmp_path / "data", rng)
    backbone = ["--backbone", str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32"]
    head_path, report_path = tmp_path / "head.safetensors", tmp_path / "r.json"
    assert main(["train", str(data.root), *backbone, "--mode", "full", "--epochs", "5",
                 "-o", str(head_path)]) == 0
    head = load_head(head_path)
    assert (head.info.training["engine"], head.info.training["dtype"]) == ("torch", "float32")
    capsys.readouterr()
    assert main(["evaluate", str(data.root), "--head", str(head_path), "--device", "cpu",
                 "--engine", "onnxruntime", "--dtype", "int8", "--json", str(report_path)]) == 0
    out = capsys.readouterr().out
    asked = out.index("== features of engine onnxruntime, dtype int8 (asked for)")
    trained = out.index("== features of engine torch, dtype float32 (the head was trained on)")
    assert asked < trained and out.count("Pairwise preferences (160 pairs)") == 2
    report = json.loads(report_path.read_text())
    assert report["features"] == {"engine": "onnxruntime", "dtype": "int8"}
    reference = report["trained_on_features"]
    assert (reference["engine"], reference["dtype"]) == ("torch", "float32")
    assert key_tree(reference["report"]) == key_tree({k: v for k, v in report.items()
                                                      if k not in ("features",
                                                                   "trained_on_features")})
    int8, fp32 = report["patch"]["eval"]["head"], reference["report"]["patch"]["eval"]["head"]
    assert int8["n_images"] == fp32["n_images"] == 2
    assert int8["auroc"] == pytest.approx(fp32["auroc"], abs=0.1)
    # The torch features came from train's cache; the int8 ones are cached apart.
    assert len(list((data.root / ".cache" / "features").rglob("*.npz"))) == 12
