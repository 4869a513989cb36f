"""Claiming an output directory (run/claim.py): the same claim resumes, another is refused once
output is finished and replaces one that finished nothing, a foreign directory is refused."""

import json
import re
import shutil

import pytest
from conftest import tiny_config

from nrc_data.contract.writer import FrameStore
from nrc_data.run.claim import claim_output, replace_marked_output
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
    from nrc_data.contract.manifest import dataset_kind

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


# --- an output written whole, marked by a file listing its files -------------------------------

def write_whole(root, files, last="done.json"):
    """An output of ``files`` written whole into ``root``, as export and segment write theirs."""
    replace_marked_output(root, ".mark", "a test output", files, last, {"by": "test"})
    for f in files:
        (root / f).parent.mkdir(parents=True, exist_ok=True)
        (root / f).write_text(f)


def tree(root):
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*"))


def test_a_marked_output_is_replaced_by_removing_the_files_its_marker_lists(tmp_path):
    write_whole(tmp_path, ["a/1.png", "a/2.png", "b/c/3.png", "done.json"])
    (tmp_path / "a/.2.png.tmp").write_text("an interrupted write")
    write_whole(tmp_path, ["a/1.png", "d/4.png", "done.json"])
    assert tree(tmp_path) == [".mark", "a", "a/1.png", "d", "d/4.png", "done.json"]  # b/ and b/c/ went
    assert json.loads((tmp_path / ".mark").read_text()) == {"by": "test", "files": ["a/1.png", "d/4.png", "done.json"]}


@pytest.mark.parametrize("stranger,named", [("notes/important.txt", "notes/"), ("a/mine.png", "a/mine.png"),
                                            ("README.user", "README.user"), ("a/sub/x", "a/sub/")])
def test_a_marked_output_holding_anything_else_is_refused_and_left_whole(tmp_path, stranger, named):
    write_whole(tmp_path, ["a/1.png", "done.json"])
    (tmp_path / stranger).parent.mkdir(parents=True, exist_ok=True)
    (tmp_path / stranger).write_text("mine")
    before = tree(tmp_path)
    with pytest.raises(DatasetError, match=f"^{tmp_path}: holds {re.escape(named)}, which is no file of a test output"):
        write_whole(tmp_path, ["done.json"])
    assert tree(tmp_path) == before


def test_a_symlink_where_a_listed_folder_was_is_refused_and_its_target_untouched(tmp_path):
    write_whole(tmp_path / "out", ["a/1.png", "done.json"])
    shutil.rmtree(tmp_path / "out/a")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine/1.png").write_text("mine")
    (tmp_path / "out/a").symlink_to(tmp_path / "mine")
    with pytest.raises(DatasetError, match="holds a, which is no file"):
        write_whole(tmp_path / "out", ["done.json"])
    assert (tmp_path / "mine/1.png").read_text() == "mine"


@pytest.mark.parametrize("marker,says", [({"source": "x"}, "lists no files (written by an older nrc?)"),
                                         ({"files": ["../outside.txt"]}, "lists '../outside.txt', not a path inside"),
                                         ({"files": ["/etc/passwd"]}, "lists '/etc/passwd', not a path inside")])
def test_a_marker_that_lists_no_files_or_files_outside_is_refused(tmp_path, marker, says):
    (tmp_path / "out").mkdir()
    (tmp_path / "out/.mark").write_text(json.dumps(marker))
    (tmp_path / "outside.txt").write_text("mine")
    with pytest.raises(DatasetError, match=re.escape(f"{tmp_path / 'out/.mark'}: {says}")):
        write_whole(tmp_path / "out", ["done.json"])
    assert (tmp_path / "outside.txt").exists() and tree(tmp_path / "out") == [".mark"]
