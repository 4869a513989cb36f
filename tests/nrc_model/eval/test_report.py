"""nrc_model/eval/report.py: the result tables, exactly as the commands print them; results of
other checkpoints refused, unscored results shown so."""

import json
from pathlib import Path

import pytest

from nrc_model.eval.configs import VARIANTS
from nrc_model.eval.report import ablation_table, classes_table, depth_order_table, format_table, report, segment_table


def scores(ari, shared=True):
    return {"ari": ari, "fg_ari": 0.5, "ari_instance": ari, "ari_class": 0.25, "fg_ari_instance": None,
            "fg_ari_class": 0.5, "category_nmi": 0.125, "category_nmi_fg": 0.0, "code_purity_fg": 1.0,
            "shared_labels": shared}


METRICS = {"frames": 4, "protocol": "all", "active_codes": 9, **scores(0.75),
           "baselines": {"kmeans_rgb": scores(-0.5, shared=False)}}


def test_a_table_pads_columns_and_writes_floats_to_three_decimals_and_none_as_a_dash():
    assert format_table([("a", 0.12345, None), ("bbbb", 3, 1.0)], ("x", "y", "z")).splitlines() == \
        ["x     y      z", "a     0.123  -", "bbbb  3      1.000"]  # no trailing spaces
    # a random baseline's score a hair below zero: 0.000, not -0.000
    assert format_table([("random", -0.0001, -0.0004999, -0.0005)], ("m", "a", "b", "c")).splitlines()[1].split() == \
        ["random", "0.000", "0.000", "-0.001"]


def test_segment_table_is_titled_and_marks_per_frame_methods():
    lines = segment_table(METRICS).splitlines()
    assert lines[0] == "4 frames, protocol all, 9 active codes"
    assert lines[1].split() == ["method", "ARI", "FG-ARI", "ARI", "inst", "ARI", "class", "FG", "inst", "FG", "class",
                                "NMI", "NMI", "fg", "purity", "fg"]
    assert lines[2].split() == ["NRC", "0.750", "0.500", "0.750", "0.250", "-", "0.500", "0.125", "0.000", "1.000"]
    assert lines[3].split()[:3] == ["kmeans_rgb", "*", "-0.500"]
    assert lines[4].startswith("ARI, FG-ARI: per frame") and lines[5].startswith("* labels per frame")


IDENTITY = {"checkpoint_sha256": "c" * 64, "frames_sha256": "f" * 64, "split": "test", "split_from_sha256": "a" * 64,
            "max_frames": None}
DEPTH = {"accuracy": 0.625, "n_pairs": 8, "ties": 0, "frames": 4, "scored_frames": 4, "protocol": "all",
         "baseline": {"name": "k", "accuracy": 0.5, "n_pairs": 8}}


def write_results(tmp_path, seg=None, do=None):
    (tmp_path / "seg").mkdir(exist_ok=True)
    (tmp_path / "seg/metrics.json").write_text(json.dumps({**METRICS, "identity": IDENTITY, **(seg or {})}))
    (tmp_path / "do.json").write_text(json.dumps({**DEPTH, "identity": IDENTITY, **(do or {})}))
    return tmp_path / "seg", tmp_path / "do.json"


def test_report_adds_the_depth_order_column(tmp_path):
    text, notes = report(*write_results(tmp_path))
    lines = text.splitlines()
    assert lines[0] == "8 object pairs for depth order, from 4 frames, protocol all"
    assert lines[1] == "4 frames, protocol all, 9 active codes"
    assert lines[2].endswith("depth order") and lines[3].split()[-1] == "0.625" and lines[4].split()[-1] == "0.500"
    assert notes == []


def test_report_refuses_results_of_another_checkpoint_or_frame_dataset_and_notes_those_without(tmp_path):
    other = {"identity": {**IDENTITY, "checkpoint_sha256": "d" * 64}}
    with pytest.raises(ValueError) as e:
        report(*write_results(tmp_path, do=other))
    assert str(e.value) == (f"{tmp_path / 'do.json'}: made with another checkpoint than {tmp_path / 'seg/metrics.json'} "
                            "(sha256 dddddddddddd against sha256 cccccccccccc); join results of one checkpoint on one split "
                            "of one frame dataset, by one protocol")
    with pytest.raises(ValueError, match="made with another frame dataset"):
        report(*write_results(tmp_path, seg={"identity": {**IDENTITY, "frames_sha256": "e" * 64}}))
    seg, do = write_results(tmp_path)
    older = json.loads(do.read_text())
    del older["identity"], older["protocol"]  # as depth-order wrote it before it recorded them
    do.write_text(json.dumps(older))
    _, notes = report(seg, do)
    assert notes == [f"{do}: records no checkpoint, frame dataset, split, protocol (an older command wrote it); "
                     "whether it belongs with the others there is not checked"]
    assert report(seg, do)[0].splitlines()[0] == "8 object pairs for depth order, from 4 frames"  # no protocol to show


@pytest.mark.parametrize("do, says", [
    ({"identity": {**IDENTITY, "split": None, "split_from_sha256": None}},
     "made with another split than {seg} (every scene against 'test' of pairs sha256 aaaaaaaaaaaa)"),
    ({"identity": {**IDENTITY, "split": "val"}}, "made with another split than {seg} ('val' of pairs"),
    ({"identity": {**IDENTITY, "split_from_sha256": "b" * 64}}, "('test' of pairs sha256 bbbbbbbbbbbb against 'test'"),
    ({"protocol": "paper"}, "made with another protocol than {seg} (paper against all)"),
])
def test_report_refuses_results_of_another_split_or_protocol(tmp_path, do, says):
    # these were joined without a word: depth order over every scene beside segment's test split
    with pytest.raises(ValueError) as e:
        report(*write_results(tmp_path, do=do))
    assert str(e.value).startswith(f"{tmp_path / 'do.json'}: ")
    assert says.format(seg=tmp_path / "seg/metrics.json") in str(e.value)


def test_report_notes_a_result_of_before_splits_were_recorded(tmp_path):
    older = {k: v for k, v in IDENTITY.items() if k in ("checkpoint_sha256", "frames_sha256")}
    seg, do = write_results(tmp_path, seg={"identity": older})
    assert report(seg, do)[1] == [f"{seg / 'metrics.json'}: records no split (an older command wrote it); whether it "
                                  "belongs with the others there is not checked"]


def test_unscored_results_are_shown_as_such(tmp_path):
    unscored = {k: None for k in ("ari", "fg_ari", "ari_instance", "ari_class", "fg_ari_instance", "fg_ari_class",
                                  "category_nmi", "category_nmi_fg", "code_purity_fg")}
    seg = {**unscored, "scored_frames": 0, "baselines": {"kmeans_rgb": {**unscored, "shared_labels": False}}}
    do = {"accuracy": None, "n_pairs": 0, "scored_frames": 0, "baseline": {"name": "k", "accuracy": None, "n_pairs": 0}}
    lines = report(*write_results(tmp_path, seg, do))[0].splitlines()
    assert lines[0] == "depth order, protocol all: nothing scored (none of the 4 frames has both depth and an instance map)"
    assert lines[1] == "4 frames, protocol all, 9 active codes: nothing scored (no frame has an instance map)"
    assert lines[3].split() == ["NRC"] + ["-"] * 10
    lines = report(*write_results(tmp_path, {"scored_frames": 3}))[0].splitlines()
    assert lines[1] == "4 frames, protocol all, 9 active codes (3 scored; the others have no instance map)"


def test_depth_order_classes_and_ablation_tables(tmp_path):
    result = {"accuracy": 0.625, "n_pairs": 8, "baseline": {"name": "kmeans_rgb segments with NRC depth",
                                                           "accuracy": None, "n_pairs": 0}}
    assert [line.split() for line in depth_order_table(result).splitlines()] == \
        [["method", "accuracy", "pairs"], ["NRC", "0.625", "8"], ["kmeans_rgb", "segments", "with", "NRC", "depth", "-", "0"]]
    (tmp_path / "classes.json").write_text(json.dumps({"classes": [
        {"class_name": "Wall", "share": 0.5, "code": 3, "code_share_of_class": 0.75, "code_purity": 0.5}]}))
    lines = classes_table(tmp_path, 4).splitlines()
    assert lines[0] == f"NRC's codes per class, every pixel with an instance of 4 frames ({tmp_path / 'classes.json'}):"
    assert lines[2].split() == ["Wall", "0.500", "3", "0.750", "0.500"]
    (tmp_path / "classes.json").write_text(json.dumps({"classes": []}))  # frames without instance maps
    assert classes_table(tmp_path, 4) == ("NRC's codes per class: no classes, no frame of the 4 has an instance map "
                                          f"({tmp_path / 'classes.json'})")
    row = {"label": None, "ari": 0.1, "fg_ari_class": 0.2, "category_nmi_fg": 0.3, "active_codes": 25,
           "final_psnr": 20.0, "step": 2}
    rows = {v.name: {**row, "label": v.label} for v in reversed(VARIANTS)}  # the paper's order, whatever the file's
    lines = ablation_table({"rows": rows}).splitlines()
    assert [line.split("  ")[0] for line in lines[1:]] == [v.label for v in VARIANTS]


def test_results_whose_identity_lacks_the_split_datasets_sha256_are_joined_not_traced_back():
    from nrc_model.eval.results import joined_identity

    identity = {"checkpoint_sha256": "a" * 64, "frames_sha256": "b" * 64, "split": "test"}  # no split_from_sha256
    assert joined_identity({Path("seg/metrics.json"): {"identity": identity, "protocol": "paper"},
                            Path("do.json"): {"identity": identity, "protocol": "paper"}}) == []
