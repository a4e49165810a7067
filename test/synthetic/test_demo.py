"""The demo's reporting (the demo itself runs for a minute: `make demo`, not a test)."""

from __future__ import annotations

from pathlib import Path

from affordance_ros.synthetic import demo


def test_training_line_without_held_out_pairs_says_n_a():
    """Very few pairs leave none held out: train_data_dir's val accuracy is None."""
    line = demo.training_line({"n_pairs": 3, "n_val": 0, "val_accuracy": None},
                              Path("out/head.safetensors"))
    assert line == "linear head: 3 pairs, val accuracy n/a -> out/head.safetensors"
    assert "0.812" in demo.training_line({"n_pairs": 900, "val_accuracy": 0.8123},
                                         Path("head.safetensors"))
