"""A fixed-seed tiny policy still computes the committed loss, gradients and actions."""

import torch
from safetensors.torch import load_file

from tests.artifacts.make_backward_compat import ARTIFACT, compute_outputs


def test_outputs_match_the_committed_artifact():
    expected = load_file(str(ARTIFACT))
    actual = compute_outputs()
    assert actual.keys() == expected.keys()
    for key in expected:
        assert actual[key].shape == expected[key].shape, key
        torch.testing.assert_close(actual[key], expected[key], rtol=1e-4, atol=1e-6, msg=key)
