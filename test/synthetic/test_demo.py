"""The demo's reporting (the demo itself runs for a minute: `make demo`, not a test)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from random_heads import heads_for

from affordance_ros.core.images import read_rgb
from affordance_ros.core.panels import heatmap_panel
from affordance_ros.core.pipeline import Pipeline, PipelineSettings
from affordance_ros.synthetic import demo


def test_training_line_without_held_out_pairs_says_n_a():
    """Very few pairs leave none held out: train_data_dir's val accuracy is None."""
    line = demo.training_line({"n_pairs": 3, "n_val": 0, "val_accuracy": None},
                              Path("out/head.safetensors"))
    assert line == "linear head: 3 pairs, val accuracy n/a -> out/head.safetensors"
    assert "0.812" in demo.training_line({"n_pairs": 900, "val_accuracy": 0.8123},
                                         Path("head.safetensors"))


def test_each_real_photo_is_scored_once_and_the_pictures_are_as_before(tiny_backbone,
                                                                       tmp_path, monkeypatch):
    """Step 6 draws the first photo's grasps from its panel's result (it ran the photo
    through the pipeline a second time): one forward a photo, the same pictures."""
    pipeline = Pipeline(tiny_backbone, heads_for(tiny_backbone, ("graspable",)),
                        PipelineSettings.from_settings({"top_k": 3}))
    forwards = []
    features = tiny_backbone.features
    monkeypatch.setattr(tiny_backbone, "features",
                        lambda images: forwards.append(len(images)) or features(images))
    demo.photo_pictures(tmp_path, pipeline)
    assert forwards == [1] * len(demo.PHOTOS)
    for photo in demo.PHOTOS:   # what each picture was, made as before
        rgb = read_rgb(photo)
        np.testing.assert_array_equal(read_rgb(tmp_path / "photos" / photo.name),
                                      heatmap_panel(pipeline, rgb)[0])
    first = demo.PHOTOS[0]
    np.testing.assert_array_equal(
        read_rgb(tmp_path / "grasps" / f"{first.stem}.png"),
        demo.grasp_picture(pipeline, read_rgb(first), f"{first.name} (CC0)", "shipped head"))
