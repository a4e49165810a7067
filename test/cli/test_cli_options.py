"""Option names mean one thing across subcommands: ``--head`` is always a head file."""

from __future__ import annotations

import pytest

from affordance_ros.cli import main


def _help(capsys, command: str) -> str:
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
    assert info.value.code == 0
    return capsys.readouterr().out


def test_train_takes_the_head_kind_as_kind(capsys):
    assert "--kind {linear,mlp}" in _help(capsys, "train")
    with pytest.raises(SystemExit) as info:
        main(["train", "data", "--head", "mlp"])
    assert info.value.code == 2
    assert "unrecognized arguments: --head mlp" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["heatmap", "replay", "collect", "evaluate"])
def test_head_is_a_head_file_everywhere_else(capsys, command):
    assert "--head HEAD " in _help(capsys, command)
