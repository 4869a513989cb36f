"""nrc_model/eval/codes.py: a checkpoint's model for inference, loaded through the checkpoint
module without the training loop or the loader; its code maps at image size."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from nrc_data.contract.records import Frame
from nrc_data.run.errors import ConfigError
from nrc_model.eval.codes import code_maps, load_model


def test_evaluation_imports_neither_the_loop_nor_the_loader():
    code = ("import sys, nrc_model.eval.segment, nrc_model.eval.depth_order, nrc_model.eval.features, "
            "nrc_model.eval.figures\nprint(sorted(m for m in ('nrc_data.loading.dataset', 'nrc_model.train') if m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "[]"


def test_the_model_is_in_eval_mode_and_maps_every_pixel_to_an_active_code(tiny_checkpoint):
    model = load_model(tiny_checkpoint)
    assert not model.training
    frames = [Frame({}, {"rgb": np.random.default_rng(i).integers(0, 255, (48, 40, 3), dtype=np.uint8)}, f"k{i}")
              for i in range(3)]
    maps = code_maps(model, frames, batch=2)
    assert [m.shape for m in maps] == [(48, 40)] * 3 and all(m.dtype == np.uint16 for m in maps)
    assert max(int(m.max()) for m in maps) < model.codebook.active_codes()


def test_a_device_that_is_not_there_names_the_field(tiny_checkpoint):
    with pytest.raises(ConfigError) as e:
        load_model(tiny_checkpoint, "tpu")
    assert (e.value.field, e.value.message) == ("device", "must be cpu or cuda, got 'tpu'")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA device here"):
            load_model(tiny_checkpoint, "cuda")
