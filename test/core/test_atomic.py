"""Tests for affordance_ros.core.atomic: the mode a plain open() gives, fsync before the rename."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest

from affordance_ros.core import atomic


@pytest.fixture
def umask():
    """Set the process umask for one test, restoring it after."""
    old = os.umask(0o022)
    os.umask(old)
    yield lambda mask: os.umask(mask)
    os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_new_files_get_the_mode_a_plain_open_gives(tmp_path, umask):
    umask(0o022)
    assert mode(atomic.write_text(tmp_path / "a.json", "{}")) == 0o644
    assert mode(atomic.write_bytes(tmp_path / "b.bin", b"x")) == 0o644
    with atomic.atomic_path(tmp_path / "c.npz", suffix=".npz") as tmp:
        np.savez(tmp, x=np.zeros(2))
    assert mode(tmp_path / "c.npz") == 0o644
    with open(tmp_path / "plain.txt", "w") as handle:
        handle.write("x")
    assert mode(tmp_path / "plain.txt") == 0o644
    umask(0o027)
    assert mode(atomic.write_text(tmp_path / "d.txt", "x")) == 0o640
    assert atomic.current_umask() == 0o027


def test_a_writer_that_replaces_the_temp_file_still_gets_the_mode(tmp_path, umask):
    """safetensors' save_file writes a new 0600 file in place of the temp file: a head
    written by training must still be readable by a node running as another user."""
    from affordance_ros.core.head import Head, HeadInfo, ScoringHead, save_head

    umask(0o022)
    head = Head(ScoringHead(8).eval(), HeadInfo(backbone="tiny", feature_dim=8))
    assert mode(save_head(head, tmp_path / "head.safetensors")) == 0o644
    with atomic.atomic_path(tmp_path / "swapped.bin") as tmp:
        tmp.unlink()
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT, 0o600)
        os.close(fd)
    assert mode(tmp_path / "swapped.bin") == 0o644


def test_an_existing_target_keeps_its_mode(tmp_path, umask):
    umask(0o022)
    path = atomic.write_text(tmp_path / "secret.txt", "old")
    path.chmod(0o600)
    atomic.write_text(path, "new")
    assert (path.read_text(), mode(path)) == ("new", 0o600)
    path.chmod(0o664)
    atomic.write_text(path, "newer")
    assert mode(path) == 0o664


def test_umask_without_proc(tmp_path, umask, monkeypatch):
    monkeypatch.setattr(atomic, "_PROC_STATUS", str(tmp_path / "missing"))
    umask(0o077)
    assert atomic.current_umask() == 0o077
    assert atomic.current_umask() == 0o077   # reading it left it unchanged
    assert mode(atomic.write_text(tmp_path / "a.txt", "x")) == 0o600


def test_atomic_path_fsyncs_the_file_before_the_rename(tmp_path, monkeypatch):
    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", str(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    target = tmp_path / "head.bin"
    with atomic.atomic_path(target) as tmp:
        tmp.write_bytes(b"weights")
    assert target.read_bytes() == b"weights"
    kinds = [kind for kind, _ in events]
    assert kinds == ["fsync", "replace", "fsync"], events
    assert Path(events[0][1]).name == tmp.name           # the temp file, before the rename
    assert events[2][1] == str(tmp_path)                  # then its directory
    events.clear()
    atomic.write_text(target, "text")                     # atomic_open: the same path
    assert [kind for kind, _ in events] == ["fsync", "replace", "fsync"]


def test_failure_leaves_the_old_file_and_no_temp(tmp_path):
    target = atomic.write_text(tmp_path / "t.txt", "old")
    with pytest.raises(RuntimeError), atomic.atomic_open(target) as handle:
        handle.write("half")
        raise RuntimeError("crash")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["t.txt"]
