"""One source of defaults: config/affordance.yaml, the node's parameter descriptions and the
parameter table of docs/node.md must agree (a circular check against load_defaults cannot)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from affordance_ros.config import PARAMETERS, ConfigError, default_config_path, load_defaults

NODE_DOC = Path(__file__).resolve().parents[1] / "docs" / "node.md"


def _node_doc_parameters() -> dict[str, list[str]]:
    """Rows of the docs/node.md table headed | parameter | default | ...: name -> cells."""
    lines = NODE_DOC.read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| parameter | default"))
    rows = {}
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        rows[cells[0].strip("`")] = cells[1:]
    return rows


def _yaml_text(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return '""' if value == "" else str(value)


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else str(value)


def test_node_doc_table_lists_every_parameter_with_its_default_range_and_mutability():
    rows, defaults = _node_doc_parameters(), load_defaults()
    assert list(rows) == list(PARAMETERS)
    for name, (default, limits, run_time, _description) in rows.items():
        spec = PARAMETERS[name]
        assert default == f"`{_yaml_text(defaults[name])}`", name
        assert run_time == ("read-only" if spec.read_only else "settable"), name
        if spec.choices:
            assert limits == ", ".join(spec.choices), name
        elif spec.low is not None:
            expected = f"{_number(spec.low)} .. {_number(spec.high)}"
            step = f", step {_number(spec.step)}" if spec.step > 1 else ""
            assert re.sub(r"\s+", " ", limits) in (expected, expected + step), name


@pytest.mark.parametrize("line, value, problem", [
    ("depth_slop: 0.05", "depth_slop: 0", None),  # an integer where a float goes is a float
    ("input_size: 224", "input_size: 230", "not 112 + a multiple of 14"),
    ("top_k: 5", "top_k: 0", "outside 1 .. 100"),
    ("mode: full", "mode: tiles", "not one of full, crop"),
    ("use_depth: false", "use_depth: 'no'", "'no' is not true or false"),
    ("top_k: 5", "top_k: 5.0", "5.0 is not an integer"),
])
def test_load_defaults_checks_types_ranges_and_choices(tmp_path, line, value, problem):
    path = tmp_path / "affordance.yaml"
    text = default_config_path().read_text(encoding="utf-8")
    assert line in text
    path.write_text(text.replace(line, value), encoding="utf-8")
    if problem is None:
        assert load_defaults(path)["depth_slop"] == 0.0
        assert isinstance(load_defaults(path)["depth_slop"], float)
    else:
        expected = f"{re.escape(str(path))}: parameter .*{re.escape(problem)}"
        with pytest.raises(ConfigError, match=expected):
            load_defaults(path)
