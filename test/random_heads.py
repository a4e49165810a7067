"""Head files of random task heads on a backbone, for the tests of the pipeline and its
panels (test/core/test_pipeline.py, test_panels.py)."""

from __future__ import annotations

import torch

from affordance_ros.core.head import Head, HeadFile, HeadInfo, ScoringHead


def heads_for(backbone, tasks, seed: int = 0) -> HeadFile:
    out = []
    for offset, task in enumerate(tasks):
        torch.manual_seed(seed + offset)
        info = HeadInfo(backbone=backbone.spec, feature_dim=backbone.feature_dim, mode="full",
                        input_size=224, task=task)
        out.append(Head(ScoringHead(backbone.feature_dim).eval(), info))
    return HeadFile(out)
