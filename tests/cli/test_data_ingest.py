"""nrc-data ingest as a user runs it."""


def test_ingest_ai2thor_without_ai2thor_says_what_to_install(tmp_path):
    try:
        import ai2thor  # noqa: F401
    except ImportError:
        from click.testing import CliRunner

        from cli.data import main

        result = CliRunner().invoke(main, ["ingest", "FloorPlan1", "--format", "ai2thor", "--out", str(tmp_path / "d")])
        assert result.exit_code == 2 and "pip install 'nrc[thor]'" in result.output
