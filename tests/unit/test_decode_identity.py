"""Decoding gives the same tokens as the decoder before issue 29's speed-ups, on real held-out scenes.

Two models: the TopoGPT-S preset at random init and seed 0 (fixture `tests/fixtures/decode/S_seed0_greedy.npz`,
made by commit 521fd56's decoder with `tests/fixtures/decode/make_fixture.py`), and the small checkpoint of the
main job's family (`tests/unit/lightning/test_legacy.py` compares its greedy decodes to the code before the
restructure). Both run the 16 held-out Town10HD scenes of tests/fixtures/legacy.
"""

import sys
from pathlib import Path

import numpy as np
import torch

from topogpt.data.batches.pipeline import SampleBuilder
from topogpt.generate import generate
from topogpt.lightning import PretrainModule

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "decode"
sys.path.insert(0, str(FIXTURE))

from make_fixture import MAX_LANES, held_out_scenes, hold_eos  # noqa: E402

from topogpt.generate import LaneConstraints  # noqa: E402


def test_the_S_preset_at_seed_0_decodes_the_same_tokens_as_before():
    expected = np.load(FIXTURE / "S_seed0_greedy.npz")
    torch.manual_seed(0)
    module = PretrainModule("topogpt-s").eval()
    b = SampleBuilder(module.tokenizer)(held_out_scenes(), np.random.default_rng(0))
    raster = torch.from_numpy(b["raster"])
    assert float(raster.double().abs().sum()) == float(expected["raster_sum"])  # the same conditions
    with torch.no_grad():
        prefix, grid = module.encoder(raster)
        hook = hold_eos(module.alst)
        try:
            distinct = LaneConstraints(module.tokenizer, distinct_radius=0)
            res = generate(module.alst, prefix, grid, module.tokenizer, max_lanes=MAX_LANES, constraints=distinct)
        finally:
            hook.remove()
    ids = res.ids.numpy()
    assert ids.shape == expected["ids"].shape == (16, 2 + 5 * MAX_LANES)
    mismatch = np.argwhere(ids != expected["ids"])
    assert len(mismatch) == 0, f"{len(mismatch)} tokens differ, first (row, position): {mismatch[:5].tolist()}"
    np.testing.assert_allclose(res.logprobs.numpy(), expected["logprobs"], rtol=0, atol=1e-5)
