"""The web collector tests' data directory and feature cache (test_web.py over HTTP,
test_web_sessions.py directly)."""

from __future__ import annotations

from pathlib import Path

import pytest
from annotation_data import make_data_dir

from affordance_ros.learn.cache import FeatureCache
from affordance_ros.learn.datadir import DataDir


@pytest.fixture
def data(tmp_path) -> DataDir:
    return make_data_dir(tmp_path / "data", labels=False)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("features")


@pytest.fixture
def cache(cache_dir, tiny_backbone) -> FeatureCache:
    return FeatureCache(cache_dir, backbone=tiny_backbone)
