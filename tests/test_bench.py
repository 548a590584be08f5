"""The benchmarks run on a real data folder and time what they name."""

import pytest
import torch

from bench.ccwnet_epoch import epoch_parts
from bench.ccwnet_speed import reverse_mode_effects
from ccwnet import CCWNet, ConceptSpec
from ccwnet.model import Stack

pytestmark = pytest.mark.slow


def test_one_epoch_of_a_head_is_timed_part_by_part_on_the_smoke_data(smoke):
    from pipeline.tables.splits import load_split

    parts = epoch_parts("smoke", load_split(smoke), "capsule", rows=0)
    timed = (
        "warm-up epoch",
        "references",
        "targets",
        "steps",
        "steps, double backward",
        "validation",
    )
    assert set(parts) == {*timed, "compiling", "train rows"}  # smoke: eager steps
    assert (
        all(parts[k] > 0 for k in timed) and parts["train rows"] > 100 and parts["compiling"] >= 0
    )
    assert Stack.decode_with_effects is not reverse_mode_effects  # the baseline's patch undone


def test_the_benchmarks_baseline_effects_are_the_models_effects():
    spec = ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive")))
    net = CCWNet(6, spec, "capsule", concept_dim=4, hidden=(8,)).double()
    s = net(torch.randn(5, 6, dtype=torch.float64)).s.unsqueeze(0)
    y, effects = reverse_mode_effects(net.stack(), s)
    want_y, want = net.stack().decode_with_effects(s)
    torch.testing.assert_close(effects, want, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(y, want_y, rtol=0, atol=0)
