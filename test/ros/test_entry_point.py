"""The node's command line (``ros2 run affordance node`` and ``affordance node`` run the same
``entry_point.main``): --help lists every parameter, bad ROS arguments are one line and exit 2."""

from __future__ import annotations

import pytest

from affordance_ros import cli
from affordance_ros.config import PARAMETERS, load_defaults, yaml_text
from affordance_ros.ros.entry_point import main


def _listed_with_defaults(text: str) -> None:
    defaults = load_defaults()
    for name, spec in PARAMETERS.items():
        line = next((line for line in text.splitlines() if line.startswith(f"  {name}  (")),
                    None)
        assert line is not None, f"{name} not listed"
        assert f"default {yaml_text(defaults[name])}" in line, line
        assert ("read-only" if spec.read_only else "settable at run time") in line, line
    assert "one of auto, float32, bfloat16, float16" in text  # choices
    assert "112 .. 1120, step 14" in text and "1 .. 268435456" in text  # ranges


@pytest.mark.parametrize("argv0", ["/opt/ws/install/affordance/lib/affordance/node",
                                   "affordance node"])
def test_node_help_lists_the_parameters(argv0, capfd):
    assert main([argv0, "--help"]) == 0
    out = capfd.readouterr().out
    assert out.startswith(f"usage: {argv0.rsplit('/', 1)[-1]} [-h] [--ros-args")
    _listed_with_defaults(out)


def test_cli_node_help_lists_the_parameters(capsys):
    with pytest.raises(SystemExit) as done:
        cli.main(["node", "--help"])
    assert done.value.code == 0
    _listed_with_defaults(capsys.readouterr().out)


def _broken_yaml(tmp_path) -> str:
    path = tmp_path / "broken.yaml"
    path.write_text("a: [\n")
    return str(path)


@pytest.mark.parametrize(("arguments", "expected"), [
    (["--params-file", "{tmp}/missing.yaml"], "--params-file {tmp}/missing.yaml: no such file"),
    (["--params-file", "{tmp}"], "--params-file {tmp}: is a directory"),
    (["--params-file", "{broken}"], "Couldn't parse params file: '--params-file {broken}'"),
    (["--params-file"], "Couldn't parse trailing --params-file flag"),
    (["-r", "image"], "Couldn't parse remap rule: '-r image'"),
    (["-r", "image:=bad//name"], "Couldn't parse remap rule: '-r image:=bad//name'"),
    (["-p", "top_k"], "Couldn't parse parameter override rule: '-p top_k'"),
    (["-p", "top_k:=[1,"], "Couldn't parse parameter override rule: '-p top_k:=[1,'"),
])
def test_bad_ros_arguments_are_one_line_and_exit_2(arguments, expected, tmp_path, capfd):
    values = {"tmp": str(tmp_path), "broken": _broken_yaml(tmp_path)}
    argv = ["affordance node", "--ros-args", *(a.format(**values) for a in arguments)]
    assert main(argv) == 2
    lines = capfd.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("affordance node: error: " + expected.format(**values)), lines
    assert "/project/src" not in lines[0]  # rcl's C source locations are left out


def test_a_task_the_head_file_lacks_is_refused_at_start_in_one_line(tiny_dinov2_dir, tmp_path,
                                                                    capfd):
    """``tasks`` names a task the head file does not hold: exit 2 before anything runs,
    naming the file and the tasks it has."""
    import torch

    from affordance_ros.core.head import Head, HeadInfo, ScoringHead, save_head

    torch.manual_seed(0)
    info = HeadInfo(backbone=str(tiny_dinov2_dir), feature_dim=32, mode="full", input_size=224,
                    task="cut")
    head = save_head(Head(ScoringHead(32).eval(), info), tmp_path / "cut.safetensors")
    argv = ["affordance node", "--ros-args", "-p", f"backbone:={tiny_dinov2_dir}",
            "-p", f"head:={head}", "-p", "tasks:=cut,pound", "-p", "device:=cpu"]
    assert main(argv) == 2
    lines = capfd.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0] == f"affordance node: error: {head}: no task 'pound' (its tasks: cut)", lines
