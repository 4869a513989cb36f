"""nrc_model/distributed.py: the device and rank outside torchrun, and the generators' state."""

import pytest
import torch

from nrc_data.run.errors import ConfigError
from nrc_model.distributed import gather_rng, restore_rng, rng_state, setup_device, teardown


def test_outside_torchrun_a_single_rank_on_the_cpu(monkeypatch):
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    assert setup_device("cpu") == (torch.device("cpu"), 0, 1)
    if not torch.cuda.is_available():
        assert setup_device("auto") == (torch.device("cpu"), 0, 1)
        with pytest.raises(ConfigError) as e:
            setup_device("cuda")
        assert (e.value.field, e.value.message) == ("device", "cuda: no CUDA device here")
    teardown(1)  # no process group: nothing to leave


def test_a_restored_generator_draws_again_what_it_drew():
    device = torch.device("cpu")
    saved = rng_state(device)
    first = torch.rand(5)
    restore_rng(saved, device)
    assert torch.equal(torch.rand(5), first)
    assert len(gather_rng(device, 1)) == 1 and torch.equal(gather_rng(device, 1)[0]["torch"], torch.get_rng_state())
