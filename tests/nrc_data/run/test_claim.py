"""Claiming an output directory (run/claim.py): the same claim resumes, another is refused once
output is finished and replaces one that finished nothing, a foreign directory is refused."""

import pytest
from conftest import tiny_config

from nrc_data.sources.collect import collect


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
