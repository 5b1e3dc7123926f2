"""Fixtures for the model tests: the tiny config and collated synthetic object pairs."""

from __future__ import annotations

import pytest

from oaaformer.data import SyntheticPairs, collate


@pytest.fixture(scope="session")
def pair_items():
    ds = SyntheticPairs(kind="objects", overlap="normal", num_pairs=3, seed=3, split="train")
    return [ds[i] for i in range(3)]


@pytest.fixture
def make_batch(pair_items):
    def make(indices, cfg):
        return collate([pair_items[i] for i in indices], cfg)

    return make


@pytest.fixture(autouse=True)
def single_thread():
    """Small models on a shared 2-core machine: one intra-op thread avoids oversubscription
    (measured ~10x faster per training step of the tiny model under load)."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
