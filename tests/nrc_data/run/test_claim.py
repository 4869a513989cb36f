"""Claiming an output directory (run/claim.py): the same claim resumes, another is refused once
output is finished and replaces one that finished nothing, a foreign directory is refused."""

import json
import re
import shutil

import pytest
from conftest import tiny_config

from nrc_data.contract.writer import FrameStore
from nrc_data.run.claim import claim_output
from nrc_data.run.errors import DatasetError
from nrc_data.sources.collect import collect


NOT_ASKED = object()


def claim(root, want, started=NOT_ASKED, foreign=NOT_ASKED, released=None):
    """claim_output of ``want`` on ``root`` (its record ``root/claim.json``): ``started`` and
    ``foreign`` what ``root`` holds (NOT_ASKED: must not be asked); ``released`` collects the
    releases (None: there must be none)."""
    def answer(what, value):
        def asked():
            assert value is not NOT_ASKED, f"{what} was asked"
            return value
        return asked

    def release():
        assert released is not None, "release was called"
        released.append(True)

    claim_output(root, root / "claim.json", want, started=answer("started", started),
                 foreign=answer("foreign", foreign), mismatch=lambda have: f"holds a dataset made with {have}",
                 release=release)


def test_the_same_claim_again_is_a_no_op(tmp_path):
    claim(tmp_path, {"seed": 1}, foreign=None)  # nothing there: claimed
    before = (tmp_path / "claim.json").stat()
    claim(tmp_path, {"seed": 1})  # nothing asked, nothing released, nothing written
    after = (tmp_path / "claim.json").stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    assert json.loads((tmp_path / "claim.json").read_text()) == {"seed": 1}


def test_another_claim_is_refused_once_output_is_finished_and_replaces_one_before(tmp_path):
    claim(tmp_path, {"seed": 1}, foreign=None)
    with pytest.raises(DatasetError) as e:
        claim(tmp_path, {"seed": 2}, started=True)
    assert str(e.value) == f"{tmp_path}: holds a dataset made with {{'seed': 1}}"
    assert json.loads((tmp_path / "claim.json").read_text()) == {"seed": 1}
    released = []
    claim(tmp_path, {"seed": 2}, started=False, released=released)  # nothing finished: replaced
    assert released == [True] and json.loads((tmp_path / "claim.json").read_text()) == {"seed": 2}


def test_a_directory_holding_output_without_a_claim_is_refused(tmp_path):
    with pytest.raises(DatasetError) as e:
        claim(tmp_path, {"seed": 1}, foreign="holds frames without claim.json; use another `out`")
    assert str(e.value) == f"{tmp_path}: holds frames without claim.json; use another `out`"
    assert not (tmp_path / "claim.json").exists()


def test_a_frame_store_refuses_another_generator_naming_what_differs_and_frames_it_did_not_claim(tiny_dataset,
                                                                                                  tmp_path):
    root = shutil.copytree(tiny_dataset, tmp_path / "d")
    generator = FrameStore(root).read_generator()
    FrameStore(root).claim(generator)  # the same: resumes
    with pytest.raises(DatasetError, match=r"holds a dataset made with other arguments \(differs in actions, seed\)"):
        FrameStore(root).claim({**generator, "actions": 5, "seed": 8})
    (root / "parts" / "generator.json").unlink()
    unclaimed = f"^{re.escape(str(root))}: holds frames without generator.json; use another `out`$"
    with pytest.raises(DatasetError, match=unclaimed):
        FrameStore(root).claim(generator)


def test_a_frame_store_on_a_pair_dataset_says_what_the_folder_is(tiny_pairs, tmp_path):
    from nrc_data.run.claim import dataset_kind

    root = shutil.copytree(tiny_pairs, tmp_path / "p")
    with pytest.raises(DatasetError) as e:  # was: "holds frames without generator.json"
        FrameStore(root).claim({"backend": "test"})
    assert str(e.value) == f"{root}: holds a pair dataset; use another `out`"
    (root / "manifest.json").write_text("[]")
    with pytest.raises(DatasetError, match="holds a manifest.json that is not a dataset's"):
        FrameStore(root).claim({"backend": "test"})
    assert dataset_kind(tmp_path) is None


def test_an_out_left_by_a_failed_run_can_be_reused(tmp_path, monkeypatch):
    import nrc_data.sources.collect as c

    def broken(cfg, index):
        raise MemoryError("simulated")
        yield

    monkeypatch.setattr(c, "render_scene", broken)
    with pytest.raises(MemoryError):
        collect(tmp_path / "d", tiny_config(scenes=1, actions=2))
    monkeypatch.undo()
    collect(tmp_path / "d", tiny_config(scenes=1, actions=3))  # other arguments, nothing finished: fine
