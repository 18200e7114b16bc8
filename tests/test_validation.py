"""Boundary checks of `_validation`: the output directory of a run, refused before any work."""

import os

import pytest

import hosmjax as hj


def test_output_dir_that_is_a_file_or_lies_under_one_is_refused(tmp_path):
    (tmp_path / "file").write_text("keep me")
    with pytest.raises(ValueError, match=r"--out '.*file' exists and is not a directory"):
        hj.check_output_dir(tmp_path / "file")
    with pytest.raises(ValueError, match=r"out '.*file/a/b' cannot be made: '.*file' is not a"):
        hj.check_output_dir(tmp_path / "file" / "a" / "b", "out")
    assert (tmp_path / "file").read_text() == "keep me"


def test_output_dir_missing_or_existing_is_accepted_and_not_made(tmp_path):
    new = tmp_path / "a" / "b"
    assert hj.check_output_dir(str(new)) == new  # created later by the run, not here
    assert not (tmp_path / "a").exists()
    assert hj.check_output_dir(tmp_path) == tmp_path


def test_output_dir_in_a_directory_that_cannot_be_written_is_refused(tmp_path, monkeypatch):
    # os.access, not chmod: root writes into read-only directories
    seen = []

    def access(path, mode):
        seen.append(str(path))
        return False

    monkeypatch.setattr(os, "access", access)
    with pytest.raises(ValueError, match=r"the directory '.*' is not writable"):
        hj.check_output_dir(tmp_path / "run")
    assert seen == [str(tmp_path)]  # the nearest existing directory is the one asked
