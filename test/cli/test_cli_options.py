"""Options across subcommands: ``--head`` is always a head file, every argument has a help
text with its default, output paths are checked before the work."""

from __future__ import annotations

import argparse

import pytest

from affordance_ros.cli import build_parser, main
from affordance_ros.config import load_defaults


def _help(capsys, command: str) -> str:
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
    assert info.value.code == 0
    return capsys.readouterr().out


def test_train_takes_the_head_kind_as_head_kind_or_kind(capsys):
    from affordance_ros.core.head import KINDS

    kinds = "{" + ",".join(KINDS) + "}"
    assert "neighbour_depth" in kinds
    assert f"--head-kind {kinds}, --kind {kinds}" in _help(capsys, "train")
    with pytest.raises(SystemExit) as info:
        main(["train", "data", "--head", "mlp"])
    assert info.value.code == 2
    assert "unrecognized arguments: --head mlp" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["heatmap", "replay", "collect", "evaluate"])
def test_head_is_a_head_file_everywhere_else(capsys, command):
    assert "--head HEAD " in _help(capsys, command)


def _parsers(parser: argparse.ArgumentParser):
    """``parser`` and every subcommand parser under it, depth first."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                yield from _parsers(child)


def _command_parsers(name: str) -> list[argparse.ArgumentParser]:
    """The top-level parser alone for ``affordance``, else a subcommand's parsers."""
    parser = build_parser(load_defaults())
    if name == "affordance":
        return [parser]
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return list(_parsers(commands.choices[name]))


# replay, play and record are gone over separately, with their own option work
@pytest.mark.parametrize("command", ["affordance", "heatmap", "backbone", "collect", "paint",
                                     "import-umd", "train", "evaluate", "node"])
def test_every_argument_has_help_showing_its_default(command):
    for parser in _command_parsers(command):
        formatter = parser._get_formatter()
        for action in parser._actions:
            where = f"{parser.prog} {'/'.join(action.option_strings) or action.dest}"
            assert action.help, f"{where} has no help text"
            default = action.default
            if not (default is None or default is False or default == []
                    or default is argparse.SUPPRESS):
                assert str(default) in formatter._expand_help(action), \
                    f"{where}: help does not show the default {default}"


def test_top_level_help_is_plain_text(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "affordance command" in out and "`" not in out


def test_evaluate_output_paths_are_checked_before_anything_is_loaded(tmp_path, capsys):
    """--json naming an existing directory, --vis an existing file: refused first (the head
    named here does not exist, and was what the run reached first)."""
    missing_head = str(tmp_path / "absent.safetensors")
    assert main(["evaluate", str(tmp_path), "--head", missing_head, "--json",
                 str(tmp_path)]) == 2
    assert capsys.readouterr().err == (f"affordance evaluate: error: --json {tmp_path}: "
                                       "is a directory\n")
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["evaluate", str(tmp_path), "--head", missing_head, "--vis",
                 str(blocker)]) == 2
    assert capsys.readouterr().err == (f"affordance evaluate: error: --vis {blocker}: "
                                       f"{blocker} is not a directory\n")


def test_backbone_prepare_exports_the_engine_graphs_once(tiny_dinov2_dir, onnx_cache, capsys):
    from pathlib import Path

    argv = ["backbone", "prepare", "--backbone", str(tiny_dinov2_dir), "--device", "cpu",
            "--engine", "auto", "--dtype", "auto", "--mode", "full"]
    assert main(argv) == 0
    *paths, described = capsys.readouterr().out.splitlines()
    assert [Path(p).name for p in paths] == ["224x224-float32-v1.onnx", "224x224-int8-v1.onnx"]
    assert all(Path(p).is_file() and Path(p).is_relative_to(onnx_cache) for p in paths)
    assert "onnxruntime on CPUExecutionProvider int8; int8 probe passed" in described
    assert main(["backbone", "info", "--backbone", str(tiny_dinov2_dir), "--device", "cpu",
                 "--engine", "torch", "--dtype", "int8"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "dtype int8 runs on engine onnxruntime" in err


@pytest.mark.parametrize("command", ["train", "crossval"])
def test_the_backbone_options_reach_the_feature_cache(command, tmp_path, monkeypatch):
    """Every command that computes features keys its cache with all the backbone options
    (crossval dropped ``--engine``: ``--engine onnxruntime --dtype float32`` ran torch)."""
    from affordance_ros.learn import cache

    made: list = []

    class Stop(Exception):
        pass

    def record(directory, settings=None, *rest, **kwargs):
        made.append(settings)
        raise Stop

    monkeypatch.setattr(cache, "FeatureCache", record)
    argv = [command, str(tmp_path), "--engine", "onnxruntime", "--dtype", "float32",
            "--mode", "full", "--input-size", "224"]
    argv += {"train": ["-o", str(tmp_path / "h.safetensors")], "crossval": []}[command]
    with pytest.raises(Stop):
        main(argv)
    assert made and made[0].engine == "onnxruntime" and made[0].dtype == "float32"


def test_crossval_collects_with_the_active_sampler_options_collect_takes(tmp_path, monkeypatch):
    """crossval ranks sampler settings: its folds' collection takes collect's active-sampler
    options (it took the defaults whatever was asked)."""
    from affordance_ros.learn import crossval

    plans: list = []

    class Stop(Exception):
        pass

    def record(data, cache, plan, *rest, **kwargs):
        plans.append(plan)
        raise Stop

    monkeypatch.setattr(crossval, "crossvalidate", record)
    with pytest.raises(Stop):
        main(["crossval", str(tmp_path), "--mode", "full", "--input-size", "224",
              "--pool-size", "1000", "--regimes", "0.4,0.2,0.4", "--objectness-ratio", "1.5",
              "--online-steps", "7", "--online-lr", "0.002"])
    collect = plans[0].collect
    assert (collect.pool_size, collect.weights, collect.objectness_ratio,
            collect.online_steps, collect.online_lr) == (1000, (0.4, 0.2, 0.4), 1.5, 7, 0.002)


def test_bad_regimes_are_one_line_in_crossval_too(tmp_path, capsys):
    assert main(["crossval", str(tmp_path), "--mode", "full", "--input-size", "224",
                 "--regimes", "a,b,c"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--regimes 'a,b,c' is not HH,HM,HB numbers" in err


@pytest.mark.parametrize("option, message", [
    (["--pool-size", "0"], "pool size must be at least 1, got 0"),
    (["--regimes", "1,2"], "regime weights must be 3 non-negative numbers"),
    (["--objectness-ratio", "-1"], "objectness ratio must be a positive number, got -1.0"),
    (["--online-lr", "0"], "online head needs steps >= 1 and lr > 0, got 5, 0.0"),
    (["--cross-image", "2"], "cross-image share must be in [0, 1], got 2.0")])
def test_crossval_refuses_bad_sampler_options_before_any_feature(option, message, tmp_path,
                                                                 monkeypatch, capsys):
    """Checked when the collection's options are made (they failed at the first fold's
    first query, after every image's features)."""
    from affordance_ros.learn import cache

    def no_features(*args, **kwargs):
        raise AssertionError("features computed before the options were checked")

    monkeypatch.setattr(cache, "FeatureCache", no_features)
    assert main(["crossval", str(tmp_path), "--mode", "full", "--input-size", "224",
                 *option]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


@pytest.mark.parametrize("argv, message", [
    (["--flip", "0.1"], "--flip flips simulated answers: it needs --simulate-from"),
    (["--overlap", "5"], "--overlap N needs --overlap-from RATER"),
])
def test_collect_refuses_an_option_of_a_mode_it_was_not_asked_for(capsys, tmp_path, argv,
                                                                  message):
    """Each was accepted and ignored: a GUI session without any flip, a session without any
    overlap."""
    assert main(["collect", str(tmp_path / "data"), "--rater-id", "alice", *argv]) == 2
    err = capsys.readouterr().err
    assert err == f"affordance collect: error: {message}\n"
