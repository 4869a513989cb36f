"""nrc_model/memory.py: the estimate of a training step's memory against the peak a step
really takes, the weight count against the model's, the refusal and its sizes."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from nrc_model.configs import ModelConfig, preset_model
from nrc_model.memory import check_step_fits, parameters, size, step_memory
from nrc_model.model import NRC

ROOT = Path(__file__).resolve().parents[2]

# One training step (forward, backward, Adam) in a process of its own: the peak resident memory
# it adds to the process as it was before the model was built (after a warm-up step of a model
# of a few weights, which loads what the first step of any model loads), and the estimate. The
# peak is VmHWM, the high-water mark of the process's own memory (ru_maxrss would start at the
# parent's resident memory: it is kept across the fork and exec that start the process).
MEASURE = """
import json, os, sys
import torch
from nrc_model.configs import ModelConfig
from nrc_model.memory import step_memory
from nrc_model.model import NRC

def batch(B, R, H, W):
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[W / 2, 0, W / 2], [0, W / 2, H / 2], [0, 0, 1.0]])
    d = torch.nn.functional.normalize(torch.randn(B, R, 3, generator=g) * torch.tensor([0.3, 0.3, 0.0])
                                      + torch.tensor([0, 0, 1.0]), dim=-1)
    return {"src": torch.rand(B, 3, H, W, generator=g), "K_src": K.expand(B, 3, 3).clone(),
            "src_cam2world": torch.eye(4).expand(B, 4, 4).clone(), "rays_o": torch.zeros(B, R, 3),
            "rays_d": d, "rays_rgb": torch.rand(B, R, 3, generator=g)}

def step(cfg, b):
    model = NRC(ModelConfig.from_dict(cfg))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    model(b)["loss"].backward()
    optimizer.step()

torch.set_num_threads(1)
step({"encoder": {"width": 2, "blocks": [1, 1, 1]}, "codebook": {"max_codes": 4}, "variation": {"hidden": 2},
      "decoder": {"hidden": 2, "blocks": 1, "frequencies": 1}, "render": {"coarse": 2, "fine": 1}}, batch(2, 2, 32, 32))
def status(key):
    return next(int(line.split()[1]) * 1024 for line in open("/proc/self/status") if line.startswith(key + ":"))

before = status("VmRSS")
cfg, B, R, H, W = json.loads(sys.argv[1])
step(cfg, batch(B, R, H, W))
peak = status("VmHWM") - before
print(json.dumps({"measured": peak, "estimate": step_memory(ModelConfig.from_dict(cfg), B, R, (H, W)).total}))
"""


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the resident memory from /proc")
def test_the_estimate_is_within_a_factor_of_two_of_the_peak_a_step_takes():
    tiny = preset_model("tiny").to_dict()
    fine = {**tiny, "render": {"coarse": 16, "fine": 8}}
    steps = {"sample points": (fine, 2, 512, 48, 48),  # ~250 MB of decoded points, a fine pass among them
             "encoder": (tiny, 2, 16, 384, 384)}  # ~60 MB of the encoder's activations
    children = {name: subprocess.Popen([sys.executable, "-c", MEASURE, json.dumps(args)], stdout=subprocess.PIPE,
                                       env={**os.environ, "PYTHONPATH": str(ROOT)}, text=True)
                for name, args in steps.items()}
    for name, child in children.items():
        out, _ = child.communicate(timeout=300)
        assert child.returncode == 0, name
        result = json.loads(out)
        assert result["measured"] > 5e7, (name, result)  # a step big enough that the process's own noise is small
        assert 0.5 <= result["estimate"] / result["measured"] <= 2, (name, result)


@pytest.mark.parametrize("name", ["tiny", "small", "paper"])
def test_the_weight_count_is_the_models_within_five_percent(name):
    for cfg in (preset_model(name), ModelConfig.from_dict({**preset_model(name).to_dict(),
                                                           "variation": {"enabled": False}})):
        real = sum(p.numel() for p in NRC(cfg).parameters())
        assert abs(parameters(cfg) / real - 1) < 0.05


def test_a_step_past_the_machines_memory_is_refused_in_one_line_with_the_estimate_and_the_memory():
    cpu = torch.device("cpu")
    physical = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    tiny = preset_model("tiny")
    assert check_step_fits(tiny, 4, 128, (48, 48), cpu).total < 1e8  # the tiny preset's step: about 50 MB
    huge = ModelConfig.from_dict({**tiny.to_dict(), "render": {"coarse": 16, "fine": 10**8}})
    need = step_memory(huge, 4, 128, (48, 48))
    with pytest.raises(ValueError) as e:
        check_step_fits(huge, 4, 128, (48, 48), cpu)
    assert str(e.value) == (
        f"a training step needs about {size(need.total)}, more than this machine's {size(physical)} of memory "
        f"(`batch_size` 4 x `rays` 128 x 16 coarse + 100000000 fine samples a ray: {size(need.points)}; the encoder "
        f"on 48 x 48 images: {size(need.encoder)}; the batch: {size(need.batch)}; the weights with their gradients "
        f"and Adam's moments: {size(need.weights)})")


def test_sizes_read_in_powers_of_1000_and_stay_exact_past_a_float():
    assert [size(n) for n in (999, 1000, 25_300_000_000, 1_234_000_000_000, 730 * 10**15)] == \
        ["999 B", "1 kB", "25.3 GB", "1.23 TB", "730 PB"]
    assert size(3 * 10**27) == "3.00e+27 B" and size(10**400) == "1.00e+400 B"  # 10**400 / 1000 overflows a float
