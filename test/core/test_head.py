"""Tests for affordance_ros.core.head: scorer, Bradley-Terry loss, safetensors file format."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import safetensors.torch
import torch
from safetensors.torch import save_file

from affordance_ros.core.head import (
    METADATA_KEY,
    Head,
    HeadError,
    HeadFile,
    HeadInfo,
    ScoringHead,
    add_task,
    bt_loss,
    load_head,
    load_heads,
    save_head,
    save_heads,
)
from affordance_ros.core.tasks import QUESTIONS


def make_head(kind: str = "linear", dim: int = 32, seed: int = 0) -> Head:
    torch.manual_seed(seed)
    module = ScoringHead(dim, kind, hidden=16 if kind == "mlp" else 0).eval()
    info = HeadInfo(backbone="embedded", feature_dim=dim, kind=kind, hidden=module.hidden,
                    mode="full", input_size=448, grid=(32, 32),
                    training={"n_pairs": 120, "val_accuracy": 0.875, "raters": ["ana"]})
    return Head(module, info)


def one_line(exc: BaseException) -> bool:
    return "\n" not in str(exc)


@pytest.mark.parametrize("kind", ("linear", "mlp"))
def test_save_load_round_trip(tmp_path, rng, kind):
    head = make_head(kind)
    path = save_head(head, tmp_path / "sub" / "head.safetensors")
    loaded = load_head(path)
    tokens = rng.normal(size=(7, 9, 32)).astype(np.float32)
    scores = head.score(tokens)
    assert scores.shape == (7, 9) and scores.dtype == np.float32
    np.testing.assert_array_equal(loaded.score(tokens), scores)
    assert loaded.info == head.info
    assert loaded.info.grid == (32, 32) and loaded.info.training["raters"] == ["ana"]
    assert loaded.source == str(path)
    assert loaded.module.kind == kind and not loaded.module.training


def test_file_is_safetensors_with_json_metadata(tmp_path):
    path = save_head(make_head(), tmp_path / "head.safetensors")
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as handle:
        meta = json.loads(handle.metadata()[METADATA_KEY])
        assert sorted(handle.keys()) == ["graspable.net.bias", "graspable.net.weight"]
    assert meta["backbone"] == "embedded" and meta["feature_dim"] == 32
    assert meta["mode"] == "full" and meta["input_size"] == 448 and meta["grid"] == [32, 32]
    assert meta["format_version"] == 2
    assert meta["tasks"] == [{"name": "graspable", "question": "Which patch looks more graspable?",
                              "kind": "linear", "hidden": 0, "training": {
                                  "n_pairs": 120, "val_accuracy": 0.875, "raters": ["ana"]}}]


def test_linear_head_is_w_dot_z_plus_b(rng):
    head = make_head()
    tokens = rng.normal(size=(5, 32)).astype(np.float32)
    w = head.module.net.weight.detach().numpy()[0]
    b = head.module.net.bias.item()
    np.testing.assert_allclose(head.score(tokens), tokens @ w + b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("kind", "hidden"), (("linear", 0), ("mlp", 8)))
def test_score_is_the_forward_on_a_token_grid_in_float32(rng, kind, hidden):
    """``score`` takes numpy's product for a linear head, torch's forward for an mlp: the
    same scores either way, float32 on the grid's shape whatever the tokens' dtype."""
    module = ScoringHead(32, kind, hidden).eval()
    tokens = rng.normal(size=(3, 4, 32))
    with torch.no_grad():
        expected = module(torch.from_numpy(tokens.astype(np.float32))).numpy()
    got = module.score(tokens)
    assert got.dtype == np.float32 and got.shape == (3, 4)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


def test_score_rejects_wrong_token_size(rng):
    with pytest.raises(HeadError, match="expects 32-d tokens, got 31"):
        make_head().score(rng.normal(size=(4, 31)))


@pytest.mark.parametrize(("kind", "hidden", "match"),
                         (("conv", 0, "kind must be one of"), ("mlp", 0, "hidden > 0")))
def test_bad_head_kind(kind, hidden, match):
    with pytest.raises(HeadError, match=match):
        ScoringHead(8, kind, hidden)


def test_bt_loss_by_hand():
    si = torch.tensor([2.0, 2.0, 0.0, -1.0])
    sj = torch.tensor([0.0, 0.0, 0.0, 1.0])
    label = torch.tensor([1, 0, 1, 1])
    # -log sigmoid(d) = log(1 + exp(-d)) with d = +-(si - sj) for label 1 / 0.
    expected = [math.log1p(math.exp(-2.0)), math.log1p(math.exp(2.0)), math.log(2.0),
                math.log1p(math.exp(2.0))]
    for i, value in enumerate(expected):
        assert bt_loss(si[i:i + 1], sj[i:i + 1], label[i:i + 1]).item() == \
            pytest.approx(value, rel=1e-6)
    assert bt_loss(si, sj, label).item() == pytest.approx(sum(expected) / 4, rel=1e-6)
    assert bt_loss(si, sj, label).item() == pytest.approx(
        bt_loss(sj, si, 1 - label).item(), rel=1e-6)  # swapping the pair changes nothing


def test_bt_loss_is_stable_for_large_margins():
    loss = bt_loss(torch.tensor([100.0]), torch.tensor([-100.0]), torch.tensor([0]))
    assert loss.item() == pytest.approx(200.0)


def test_feature_dim_mismatch_names_both(tmp_path):
    head = load_head(save_head(make_head(dim=32), tmp_path / "h.safetensors"))
    with pytest.raises(HeadError) as info:
        head.check_compatible("embedded", 384)
    message = str(info.value)
    assert "feature dim 32" in message and "384" in message and "'embedded'" in message
    assert str(tmp_path / "h.safetensors") in message and one_line(info.value)


def test_backbone_mismatch_names_both(tmp_path):
    head = load_head(save_head(make_head(dim=32), tmp_path / "h.safetensors"))
    with pytest.raises(HeadError) as info:
        head.check_compatible("/models/other-dinov2", 32)
    assert "'embedded'" in str(info.value) and "'/models/other-dinov2'" in str(info.value)
    head.check_compatible("embedded", 32)  # the matching pair passes


def test_preprocessing_differs():
    head = make_head()
    assert not head.preprocessing_differs("full", 448)
    assert head.preprocessing_differs("crop", 448) and head.preprocessing_differs("full", 224)


def test_missing_file(tmp_path):
    with pytest.raises(HeadError, match="no such head file"):
        load_head(tmp_path / "absent.safetensors")


def test_non_safetensors_file(tmp_path):
    path = tmp_path / "head.safetensors"
    path.write_text("this is a text file, not a head\n" * 10)
    with pytest.raises(HeadError, match=re.escape(f"{path}: not a safetensors head file")) as info:
        load_head(path)
    assert one_line(info.value)


def test_pickle_is_refused(tmp_path):
    path = tmp_path / "head.pt"
    torch.save(make_head().module.state_dict(), path)
    with pytest.raises(HeadError, match="not a safetensors head file") as info:
        load_head(path)
    assert one_line(info.value)


def test_truncated_file(tmp_path):
    path = save_head(make_head(), tmp_path / "head.safetensors")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 40])
    with pytest.raises(HeadError, match="not a safetensors head file") as info:
        load_head(path)
    assert one_line(info.value)


def v1_metadata(**fields) -> str:
    """The metadata of a head file from before tasks (format version 1, one head)."""
    return json.dumps({"backbone": "embedded", "feature_dim": 8, "kind": "linear", "hidden": 0,
                       "mode": "crop", "input_size": 224, "grid": [16, 16], "training": {},
                       "format_version": 1, **fields})


def _raw_head_file(path, metadata, tensors=None):
    tensors = tensors or {"net.weight": torch.zeros(1, 8), "net.bias": torch.zeros(1)}
    save_file(tensors, str(path), metadata=metadata)
    return path


def test_missing_metadata(tmp_path):
    path = _raw_head_file(tmp_path / "h.safetensors", None)
    with pytest.raises(HeadError, match="no 'affordance' metadata") as info:
        load_head(path)
    assert one_line(info.value)


@pytest.mark.parametrize("metadata", (
    "{ not json", '"a string"', "[1, 2]", '{"feature_dim": 8}',
    '{"backbone": "embedded", "feature_dim": 8, "colour": "red"}',
    '{"backbone": "embedded", "feature_dim": "eight"}',
    '{"backbone": "embedded", "feature_dim": -3}',
    '{"backbone": "embedded", "feature_dim": 8, "grid": 5}',
))
def test_unreadable_metadata(tmp_path, metadata):
    path = _raw_head_file(tmp_path / "h.safetensors", {METADATA_KEY: metadata})
    with pytest.raises(HeadError, match=re.escape(f"{path}: unreadable head metadata")) as info:
        load_head(path)
    assert one_line(info.value)


def test_impossible_kind_in_metadata_names_the_file(tmp_path):
    meta = '{"backbone": "embedded", "feature_dim": 8, "kind": "conv"}'
    path = _raw_head_file(tmp_path / "h.safetensors", {METADATA_KEY: meta})
    with pytest.raises(HeadError, match=re.escape(f"{path}: head kind must be one of")):
        load_head(path)


@pytest.mark.parametrize("tensors", (
    {"net.weight": torch.zeros(1, 16), "net.bias": torch.zeros(1)},          # wrong shape
    {"net.weight": torch.zeros(1, 8)},                                        # missing bias
    {"net.weight": torch.zeros(1, 8), "net.bias": torch.zeros(1), "x": torch.zeros(1)},
))
def test_wrong_weights(tmp_path, tensors):
    meta = v1_metadata()
    path = _raw_head_file(tmp_path / "h.safetensors", {METADATA_KEY: meta}, tensors)
    with pytest.raises(HeadError, match="weights do not match a linear head of dim 8") as info:
        load_head(path)
    assert one_line(info.value)


def test_save_leaves_no_temp_files(tmp_path):
    save_head(make_head(), tmp_path / "head.safetensors")
    save_head(make_head(seed=1), tmp_path / "head.safetensors")  # replace an existing one
    assert [p.name for p in tmp_path.iterdir()] == ["head.safetensors"]


def test_failed_save_keeps_the_old_file(tmp_path, monkeypatch, rng):
    path = save_head(make_head(seed=0), tmp_path / "head.safetensors")
    before = path.read_bytes()

    def crash(tensors, filename, metadata=None):
        with open(filename, "wb") as handle:
            handle.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(safetensors.torch, "save_file", crash)
    with pytest.raises(OSError, match="disk full"):
        save_head(make_head(seed=1), path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["head.safetensors"]
    monkeypatch.undo()
    tokens = rng.normal(size=(3, 32)).astype(np.float32)
    np.testing.assert_array_equal(load_head(path).score(tokens), make_head(seed=0).score(tokens))


def _nan_head_file(path, value=math.nan):
    weight = torch.zeros(1, 8)
    weight[0, 3] = value
    meta = v1_metadata()
    return _raw_head_file(path, {METADATA_KEY: meta}, {"net.weight": weight,
                                                       "net.bias": torch.zeros(1)})


@pytest.mark.parametrize("value", (math.nan, math.inf, -math.inf))
def test_non_finite_weights_are_refused_naming_file_and_tensor(tmp_path, value):
    path = _nan_head_file(tmp_path / "h.safetensors", value)
    with pytest.raises(HeadError, match=re.escape(
            f"{path}: tensor 'net.weight' has 1 NaN or infinite value(s) of 8")) as info:
        load_head(path)
    assert one_line(info.value)


def test_save_refuses_non_finite_weights(tmp_path):
    head = make_head()
    with torch.no_grad():
        head.module.net.bias.fill_(math.nan)
        head.module.net.weight[0, :2] = math.inf
    path = tmp_path / "h.safetensors"
    with pytest.raises(HeadError,
                       match=r"tensor 'graspable.net.weight' has 2 .* \(and 1 more tensor"):
        save_head(head, path)
    assert not path.exists()


def test_the_node_hot_swap_refuses_a_non_finite_head(tmp_path):
    """The node's hot swap loads through load_heads, so it refuses the head (and keeps the
    old one: a HeadError is its "head kept" answer)."""
    from types import SimpleNamespace

    from affordance_ros.ros.node import AffordanceNode

    node = SimpleNamespace(_tasks=[], pipeline=SimpleNamespace(
        backbone=SimpleNamespace(spec="embedded", feature_dim=8)))
    path = _nan_head_file(tmp_path / "h.safetensors")
    with pytest.raises(HeadError, match="NaN or infinite"):
        AffordanceNode._load_head(node, str(path))


def test_the_heatmap_command_refuses_a_non_finite_head(tmp_path, capsys):
    from affordance_ros.cli import main
    from affordance_ros.core.images import write_png

    image = write_png(tmp_path / "a.png", np.zeros((32, 32, 3), np.uint8))
    path = _nan_head_file(tmp_path / "h.safetensors")
    assert main(["heatmap", str(image), "--head", str(path), "-o", str(tmp_path / "out"),
                 "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "tensor 'net.weight'" in err and str(path) in err


@pytest.mark.parametrize(("version", "match"), (
    (99, "head format version 99 is newer than this affordance reads (3)"),
    (4, "head format version 4 is newer than this affordance reads (3)"),
    ("1", "unreadable head metadata (format_version must be an integer >= 1, got '1')"),
    (0, "unreadable head metadata (format_version must be an integer >= 1, got 0)"),
))
def test_format_version_newer_or_bad_is_refused(tmp_path, version, match):
    meta = json.loads(v1_metadata())
    meta["format_version"] = version
    path = _raw_head_file(tmp_path / "h.safetensors", {METADATA_KEY: json.dumps(meta)})
    with pytest.raises(HeadError, match=re.escape(f"{path}: {match}")) as info:
        load_head(path)
    assert one_line(info.value)
    meta["format_version"] = 1
    _raw_head_file(path, {METADATA_KEY: json.dumps(meta)})
    assert load_head(path).info.feature_dim == 8


# -- several tasks in one file ----------------------------------------------------------------
def task_head(task: str, seed: int, kind: str = "linear", question: str = "") -> Head:
    torch.manual_seed(seed)
    module = ScoringHead(32, kind, hidden=16 if kind == "mlp" else 0).eval()
    info = HeadInfo(backbone="embedded", feature_dim=32, kind=kind, hidden=module.hidden,
                    mode="full", input_size=448, grid=(32, 32), task=task, question=question,
                    training={"n_pairs": seed, "raters": [f"sim_{task}"]})
    return Head(module, info)


def _file_parts(path) -> tuple[dict[str, bytes], dict[str, dict]]:
    """Each tensor's raw bytes and each task's metadata entry, as stored."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as handle:
        tensors = {k: handle.get_tensor(k).numpy().tobytes() for k in handle.keys()}
        meta = json.loads(handle.metadata()[METADATA_KEY])
    return tensors, {task["name"]: task for task in meta["tasks"]}


def test_old_single_head_file_loads_as_the_task_graspable(tmp_path, rng):
    weight, bias = torch.from_numpy(rng.normal(size=(1, 8)).astype(np.float32)), torch.ones(1)
    path = _raw_head_file(tmp_path / "old.safetensors",
                          {METADATA_KEY: v1_metadata(training={"n_pairs": 9})},
                          {"net.weight": weight, "net.bias": bias})
    heads = load_heads(path)
    assert heads.tasks == ("graspable",) and heads.source == str(path)
    head = load_head(path)
    assert head.task == "graspable" and head.info.question == QUESTIONS["graspable"]
    assert head.info.training == {"n_pairs": 9} and head.info.grid == (16, 16)
    tokens = rng.normal(size=(4, 8)).astype(np.float32)
    np.testing.assert_allclose(head.score(tokens), tokens @ weight.numpy()[0] + 1, rtol=1e-5)


def test_several_tasks_round_trip_in_file_order(tmp_path, rng):
    heads = HeadFile([task_head("cut", 1), task_head("scoop", 2, "mlp"),
                      task_head("my_task", 3, question="Which part would you hold?")])
    path = save_heads(heads, tmp_path / "tasks.safetensors")
    loaded = load_heads(path)
    assert loaded.tasks == ("cut", "scoop", "my_task") and len(loaded) == 3
    assert [h.info.question for h in loaded] == [
        "Which region looks better to cut with?", "Which region looks better to scoop with?",
        "Which part would you hold?"]
    tokens = rng.normal(size=(3, 5, 32)).astype(np.float32)
    for head in heads:
        np.testing.assert_array_equal(loaded.head(head.task).score(tokens), head.score(tokens))
        assert loaded.head(head.task).info == head.info
    assert load_head(path).task == "cut" and load_head(path, "scoop").module.kind == "mlp"
    with pytest.raises(HeadError, match=re.escape(
            f"{path}: no task 'pound' (its tasks: cut, scoop, my_task)")):
        load_head(path, "pound")
    assert loaded.select(["my_task", "cut"]).tasks == ("my_task", "cut")


def test_adding_a_task_leaves_the_other_tasks_bit_identical(tmp_path, rng):
    path = tmp_path / "tasks.safetensors"
    assert add_task(path, task_head("graspable", 1)).tasks == ("graspable",)
    add_task(path, task_head("cut", 2))
    tensors, entries = _file_parts(path)
    heads = add_task(path, task_head("scoop", 3, "mlp"))
    assert heads.tasks == ("graspable", "cut", "scoop")
    after, after_entries = _file_parts(path)
    assert {k: v for k, v in after.items() if not k.startswith("scoop.")} == tensors
    assert {k: after_entries[k] for k in entries} == entries
    # Replacing a task keeps its place and leaves the others as they were.
    replaced = add_task(path, task_head("cut", 4))
    assert replaced.tasks == ("graspable", "cut", "scoop")
    final, final_entries = _file_parts(path)
    assert {k: v for k, v in final.items() if not k.startswith("cut.")} == \
        {k: v for k, v in after.items() if not k.startswith("cut.")}
    assert final["cut.net.weight"] != after["cut.net.weight"]
    assert final_entries["cut"]["training"]["n_pairs"] == 4
    assert final_entries["scoop"] == after_entries["scoop"]


def test_adding_a_task_of_another_backbone_is_refused_and_the_file_kept(tmp_path):
    path = save_head(task_head("graspable", 1), tmp_path / "tasks.safetensors")
    before = path.read_bytes()
    other = task_head("cut", 2)
    other.info.input_size = 224
    with pytest.raises(HeadError, match=re.escape(
            f"cannot add task 'cut' to {path}: task 'cut' has input_size 224, task "
            "'graspable' has 448")) as info:
        add_task(path, other)
    assert one_line(info.value) and path.read_bytes() == before


@pytest.mark.parametrize("name", ("Cut", "wrap-grasp", "2nd", "", "a.b", "x" * 65))
def test_task_names_must_fit_ros_names_and_tensor_prefixes(name):
    with pytest.raises(HeadError, match="is not a task name"):
        HeadInfo(backbone="embedded", feature_dim=8, task=name)


def test_a_file_of_one_task_twice_is_refused():
    with pytest.raises(HeadError, match="task 'cut' appears twice"):
        HeadFile([task_head("cut", 1), task_head("cut", 2)])


@pytest.mark.parametrize(("tasks", "tensors", "match"), (
    ([{"name": "cut"}], {"cut.net.weight": torch.zeros(1, 8), "cut.net.bias": torch.zeros(1),
                         "scoop.net.bias": torch.zeros(1)},
     "tensor 'scoop.net.bias' belongs to no task of the file"),
    ([{"name": "cut"}], {"cut.net.weight": torch.zeros(1, 8)},
     "task 'cut': weights do not match a linear head of dim 8"),
    ([{"name": "cut", "colour": "red"}], None, "unknown field(s) colour"),
    ([{"name": "Cut"}], None, "task name 'Cut' is not a task name"),
    ([], None, "tasks must be a non-empty list"),
    ([{"name": "cut"}, {"name": "cut"}], None, "task 'cut' appears twice"),
))
def test_bad_multi_task_files_are_one_line_errors(tmp_path, tasks, tensors, match):
    meta = json.loads(v1_metadata())
    for name in ("kind", "hidden", "training"):
        del meta[name]
    meta.update(format_version=2, tasks=tasks)
    tensors = tensors or {"cut.net.weight": torch.zeros(1, 8), "cut.net.bias": torch.zeros(1)}
    path = _raw_head_file(tmp_path / "h.safetensors", {METADATA_KEY: json.dumps(meta)}, tensors)
    with pytest.raises(HeadError, match=re.escape(match)) as info:
        load_heads(path)
    assert str(path) in str(info.value) and one_line(info.value)


# -- head kinds that see more than one patch --------------------------------------------------
def context_features(rng, dim: int = 32):
    from affordance_ros.core.backbone import Features
    from affordance_ros.core.geometry import plan_geometry

    tokens = rng.normal(size=(6, 7, dim)).astype(np.float32)
    return Features(tokens, rng.random((6, 7)).astype(np.float32),
                    np.linalg.norm(tokens, axis=-1), plan_geometry(84, 98, "full", 98))


@pytest.mark.parametrize(("kind", "hidden", "width"), (("neighbour", 0, 3 * 32),
                                                      ("context", 0, 4 * 32 + 5)))
def test_context_kinds_round_trip_and_record_their_inputs(tmp_path, rng, kind, hidden,
                                                          width):
    from affordance_ros.core.head import kind_inputs
    from affordance_ros.core.head_inputs import patch_inputs

    torch.manual_seed(3)
    module = ScoringHead(32, kind, hidden).eval()
    inputs = kind_inputs(kind)
    assert module.inputs == inputs and module.input_dim == width and "mean3" in inputs
    info = HeadInfo(backbone="embedded", feature_dim=32, kind=kind, hidden=hidden)
    assert info.inputs == inputs
    path = save_head(Head(module, info), tmp_path / "h.safetensors")
    meta = json.loads(safetensors.safe_open(str(path), "pt").metadata()[METADATA_KEY])
    assert meta["format_version"] == 3
    assert meta["tasks"][0]["kind"] == kind and meta["tasks"][0]["inputs"] == list(inputs)
    loaded = load_head(path)
    assert loaded.info == info and loaded.module.inputs == inputs
    feats = context_features(rng)
    scores = loaded.score_features(feats)
    assert scores.shape == (6, 7) and scores.dtype == np.float32
    np.testing.assert_allclose(scores, module.score(patch_inputs(feats, inputs)),
                               rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(scores, module(torch.from_numpy(
        patch_inputs(feats, inputs))).detach().numpy(), rtol=1e-5, atol=1e-4)
    # Its own scores depend on the neighbours: change one patch, its neighbour's score moves.
    moved = context_features(rng)
    moved.tokens[:] = feats.tokens
    moved.objectness[:] = feats.objectness
    moved.tokens[2, 2] += 5
    assert loaded.score_features(moved)[2, 3] != scores[2, 3]
    with pytest.raises(HeadError, match=rf"{kind} head expects {width}-d inputs"):
        loaded.score(feats.tokens)


def test_a_kind_sees_its_own_inputs_only():
    from affordance_ros.core.head_inputs import CONTEXT_INPUTS

    with pytest.raises(HeadError, match="a mlp head sees token, not token, mean3"):
        ScoringHead(8, "mlp", 4, CONTEXT_INPUTS)


def test_token_heads_score_features_as_their_tokens(rng):
    head = make_head()
    feats = context_features(rng)
    np.testing.assert_array_equal(head.score_features(feats), head.score(feats.tokens))


def test_a_file_of_context_and_linear_tasks(tmp_path, rng):
    torch.manual_seed(0)
    context = Head(ScoringHead(32, "context").eval(),
                   HeadInfo(backbone="embedded", feature_dim=32, kind="context",
                            mode="full", input_size=448, grid=(32, 32), task="cut"))
    path = tmp_path / "tasks.safetensors"
    add_task(path, task_head("graspable", 1))
    before = _file_parts(path)[0]
    heads = add_task(path, context)
    assert heads.tasks == ("graspable", "cut")
    tensors, meta = _file_parts(path)
    assert meta["graspable"]["inputs"] == ["token"] and meta["cut"]["kind"] == "context"
    assert all(tensors[name] == value for name, value in before.items())
    feats = context_features(rng)
    np.testing.assert_array_equal(heads.head("cut").score_features(feats),
                                  context.score_features(feats))
    assert heads.head("graspable").info.kind == "linear"


def test_a_version_3_task_with_bad_inputs_is_refused(tmp_path):
    meta = {"backbone": "embedded", "feature_dim": 8, "mode": "full", "input_size": 224,
            "grid": [16, 16], "format_version": 3,
            "tasks": [{"name": "graspable", "kind": "context", "hidden": 0,
                       "inputs": ["token", "normals"]}]}
    path = _raw_head_file(tmp_path / "h.safetensors", {METADATA_KEY: json.dumps(meta)})
    with pytest.raises(HeadError, match=re.escape(f"{path}: unreadable head metadata (head "
                                                  "inputs ['token', 'normals']")):
        load_head(path)


# -- depth heads ------------------------------------------------------------------------------
@pytest.mark.parametrize(("kind", "width"), (("depth", 32 + 6), ("neighbour_depth", 3 * 32 + 6)))
def test_depth_kinds_round_trip_say_they_need_depth_and_score_it(tmp_path, rng, kind, width):
    from dataclasses import replace

    from affordance_ros.core.head import kind_inputs
    from affordance_ros.core.head_inputs import InputError, patch_inputs

    torch.manual_seed(4)
    module = ScoringHead(32, kind).eval()
    assert module.input_dim == width and "depth" in kind_inputs(kind)
    info = HeadInfo(backbone="embedded", feature_dim=32, kind=kind)
    path = save_head(Head(module, info), tmp_path / "h.safetensors")
    meta = json.loads(safetensors.safe_open(str(path), "pt").metadata()[METADATA_KEY])
    assert meta["format_version"] == 3 and meta["tasks"][0]["inputs"][-1] == "depth"
    loaded = load_head(path)
    assert loaded.info == info and loaded.needs_depth and not make_head().needs_depth
    heads = load_heads(path)
    assert heads.needs_depth() and not heads.needs_depth(["cut"])
    feats = replace(context_features(rng), depth=rng.normal(size=(6, 7, 6)).astype(np.float32))
    scores = loaded.score_features(feats)
    np.testing.assert_allclose(scores, module.score(patch_inputs(feats, kind_inputs(kind))),
                               rtol=1e-5, atol=1e-4)
    deeper = replace(feats, depth=feats.depth.copy())
    deeper.depth[3, 4, 1] += 10   # a taller patch scores otherwise, its neighbours not
    moved = loaded.score_features(deeper) != scores
    assert moved[3, 4] and moved.sum() == 1
    with pytest.raises(InputError, match="needs the frame's depth inputs"):
        loaded.score_features(context_features(rng))
