"""oaaformer.io.rng_state: generator states survive a weights-only checkpoint round trip as plain
data and continue exactly; the older tuple/numpy-array layout restores the same way."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from oaaformer.io.rng_state import capture_rng_state, plain_rng_state, restore_rng_state


def _draws():
    """A few values from every generator, including numpy's cached second gaussian."""
    return (
        random.random(),
        random.gauss(0.0, 1.0),
        np.random.standard_normal(),
        np.random.rand(3).tolist(),
        np.random.randint(0, 2**31, 4).tolist(),
        torch.rand(3).tolist(),
        torch.randint(0, 100, (4,)).tolist(),
    )


@pytest.fixture
def seeded():
    random.seed(11)
    np.random.seed(12)
    torch.manual_seed(13)
    random.gauss(0.0, 1.0)  # python keeps a spare gaussian (gauss_next)
    np.random.standard_normal()  # so does numpy (has_gauss, gauss)


def test_plain_layout_round_trips_through_weights_only(tmp_path, seeded):
    state = capture_rng_state(torch.device("cpu"))
    expected = _draws()
    assert isinstance(state["python"], list) and isinstance(state["python"][1], list)
    assert state["numpy"]["bit_generator"] == "MT19937" and len(state["numpy"]["state"]["key"]) == 624
    assert state["torch"].dtype == torch.uint8 and state["cuda"] is None
    torch.save(state, tmp_path / "rng.pth")
    loaded = torch.load(tmp_path / "rng.pth", weights_only=True)  # plain data: no allow-list needed
    _draws()  # move every generator on
    restore_rng_state(loaded, torch.device("cpu"))
    assert _draws() == expected


def test_the_older_layout_restores_exactly(seeded):
    legacy = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(), "cuda": None}
    expected = _draws()
    restore_rng_state(legacy)
    assert _draws() == expected
    plain = plain_rng_state(legacy)
    assert plain["numpy"]["state"]["key"] == legacy["numpy"][1].tolist()
    assert plain["numpy"]["has_gauss"] == legacy["numpy"][3] == 1
    restore_rng_state(plain)
    assert _draws() == expected


def test_bad_states_are_named():
    good = capture_rng_state()
    with pytest.raises(ValueError, match="rng state must be a dict"):
        restore_rng_state([1, 2])
    with pytest.raises(ValueError, match=r"'torch' must be a uint8 tensor, got torch.float32"):
        restore_rng_state(dict(good, torch=torch.zeros(3)))
    with pytest.raises(ValueError, match="'python' must be"):
        restore_rng_state(dict(good, python="x"))
