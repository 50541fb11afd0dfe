"""A failed write leaves the target as it was and no temporary file behind."""

from __future__ import annotations

import pytest

from recon.io._atomic import atomic_write, atomic_write_text


def test_failed_write_leaves_nothing(tmp_path):
    target = tmp_path / "mesh.ply"
    with pytest.raises(RuntimeError):
        with atomic_write(target) as fh:
            fh.write(b"half a mesh")
            raise RuntimeError("disk on fire")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_failed_overwrite_keeps_the_old_file(tmp_path):
    target = tmp_path / "r.json"
    atomic_write_text(target, "old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_write(target) as fh:
            fh.write(b"new, but interrupted")
            raise KeyboardInterrupt
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_write_creates_parent_folders(tmp_path):
    target = tmp_path / "a" / "b" / "c.txt"
    atomic_write_text(target, "x")
    assert target.read_text() == "x"


def test_written_file_has_default_permissions(tmp_path):
    import os

    umask = os.umask(0)
    os.umask(umask)
    target = tmp_path / "m.ply"
    atomic_write_text(target, "x")
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask
