import json

import pytest

from studies import outdir


def test_claim_writes_config_and_allows_same_study(tmp_path):
    out = tmp_path / "o"
    outdir.claim(out, "locomotion", {"seeds": 2, "envs": ["hopper"]}, must_match=("seeds",))
    assert json.loads((out / "config.json").read_text())["study"] == "locomotion"
    # A rerun with a different grid list but the same shared settings is a resume, not a conflict.
    outdir.claim(out, "locomotion", {"seeds": 2, "envs": ["hopper", "ant"]}, must_match=("seeds",))


def test_claim_refuses_another_study_and_changed_settings(tmp_path):
    out = tmp_path / "o"
    outdir.claim(out, "convergence", {"quick": True})
    before = (out / "config.json").read_text()
    with pytest.raises(ValueError, match="holds results of study 'convergence'"):
        outdir.claim(out, "locomotion", {"seeds": 2})
    assert (out / "config.json").read_text() == before  # nothing overwritten
    outdir.claim(tmp_path / "p", "locomotion", {"seeds": 2}, must_match=("seeds",))
    with pytest.raises(ValueError, match="seeds=2"):
        outdir.claim(tmp_path / "p", "locomotion", {"seeds": 3}, must_match=("seeds",))


def test_claim_refuses_foreign_nonempty_folder_and_files(tmp_path):
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty"):
        outdir.claim(tmp_path / "f", "locomotion", {})
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="is a file"):
        outdir.claim(tmp_path / "file", "locomotion", {})
