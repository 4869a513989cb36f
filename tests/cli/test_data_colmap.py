"""nrc-data ingest --format colmap and export --format colmap as a user runs them."""

import capture_writers as fixtures
from click.testing import CliRunner

from cli.data import main


def run(*args):
    quiet = ["--no-progress"] if args[0] == "ingest" else []  # the bar's lines would mix with the output
    return CliRunner().invoke(main, [str(a) for a in args] + quiet)


def test_ingest_of_a_scene_split_into_several_models_reads_the_largest_and_says_which(tmp_path):
    cameras, images, _ = fixtures.colmap_scene()
    fixtures.write_colmap_capture(tmp_path / "garden", cameras, images, model_dir="sparse/1", text=False)
    fixtures.write_colmap_binary(tmp_path / "garden/sparse/0", cameras, images[:2])
    result = run("ingest", tmp_path / "garden", "--format", "colmap", "--out", tmp_path / "a", "--resize", "32x24")
    assert result.exit_code == 0, result.output
    assert ("read sparse/1 (6 images), the largest of 2 models (sparse/0: 2); --colmap-model N reads sparse/N"
            in result.output)
    assert result.output.strip().endswith("1 scene(s), 1 video(s), 6 frames")
    result = run("ingest", tmp_path / "garden", "--format", "colmap", "--out", tmp_path / "b", "--resize", "32x24",
                 "--colmap-model", "0")
    assert result.exit_code == 0 and "largest" not in result.output
    assert result.output.strip().endswith("1 scene(s), 1 video(s), 2 frames")


def test_ingest_of_a_rig_capture_is_one_video_posed_by_its_frames_and_says_so(tmp_path):
    fixtures.colmap_rig_capture(tmp_path / "rig", binary=True)
    result = run("ingest", tmp_path / "rig", "--format", "colmap", "--out", tmp_path / "a")
    assert result.exit_code == 0, result.output
    assert ("posed by their frames' rig poses and their cameras' in the rig: rig 1 of cameras 1, 2 (3 frames); "
            "rig 2 of cameras 3, 4 (3 frames); one video, its images in name order") in result.output
    assert result.output.strip().endswith("1 scene(s), 1 video(s), 12 frames")
