"""``spider_jax.io.staged_dir``: an output folder is written beside its final path and swapped in only when
complete; a failure leaves the earlier folder as it was and no temporary folder behind, and with a rule
only a folder we wrote is replaced."""

from __future__ import annotations

import json
import os

import pytest

from spider_jax.io import OutputExistsError, staged_dir

RULE = {"marker": "manifest.json", "fmt": "test-format", "what": "test output"}


def _write(folder, text):
    with open(os.path.join(folder, "data.txt"), "w") as f:
        f.write(text)
    with open(os.path.join(folder, "manifest.json"), "w") as f:
        json.dump({"format": "test-format"}, f)


def _read(folder):
    with open(os.path.join(folder, "data.txt")) as f:
        return f.read()


def test_complete_block_replaces_the_folder(tmp_path):
    final = tmp_path / "sub" / "out"
    with staged_dir(final) as tmp:
        assert os.path.isdir(tmp) and not os.path.exists(final)
        _write(tmp, "one")
    with staged_dir(final, overwrite=True, **RULE) as tmp:
        _write(tmp, "two")
    assert _read(final) == "two"
    assert sorted(os.listdir(final.parent)) == ["out"]


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_failed_block_leaves_the_earlier_folder(tmp_path, error):
    final = tmp_path / "out"
    with staged_dir(final) as tmp:
        _write(tmp, "one")
    with pytest.raises(error), staged_dir(final, overwrite=True, **RULE) as tmp:
        _write(tmp, "two")
        raise error
    assert _read(final) == "one"
    assert sorted(os.listdir(tmp_path)) == ["out"]


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_folder_we_did_not_write_is_never_replaced(tmp_path, overwrite):
    final = tmp_path / "out"
    final.mkdir()
    (final / "theirs.txt").write_text("keep")
    with pytest.raises(OutputExistsError), staged_dir(final, overwrite=overwrite, **RULE) as tmp:
        _write(tmp, "two")
    assert sorted(os.listdir(final)) == ["theirs.txt"]
    assert sorted(os.listdir(tmp_path)) == ["out"]
