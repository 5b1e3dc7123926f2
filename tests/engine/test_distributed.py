"""Rank placement and batch splitting: several ranks may share one GPU, and a run may resume on a
different number of ranks as long as the pairs per optimiser step stay the same."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from oaaformer.config import load_config
from oaaformer.engine.distributed import DistInfo, choose_backend
from oaaformer.engine.sampler import ResumableSampler, steps_per_epoch
from oaaformer.engine.trainer import Trainer


@pytest.mark.parametrize(
    "device,local_rank,local_world,gpus,expected",
    [
        ("cpu", 1, 2, 0, ("gloo", 0)),
        ("cuda", 0, 1, 1, ("nccl", 0)),
        ("cuda", 1, 2, 2, ("nccl", 1)),  # one GPU per rank
        ("cuda", 3, 4, 1, ("gloo", 0)),  # four ranks share the one GPU
        ("cuda", 3, 4, 2, ("gloo", 1)),  # round-robin over two GPUs
        ("cuda:0", 2, 8, 8, ("nccl", 2)),
    ],
)
def test_choose_backend(device, local_rank, local_world, gpus, expected):
    assert choose_backend(device, local_rank, local_world, gpus) == expected


def test_choose_backend_without_a_gpu_names_the_device():
    with pytest.raises(ValueError, match="no CUDA device"):
        choose_backend("cuda", 0, 2, 0)


def test_split_batches_cover_the_same_pairs_per_step():
    """One rank with batch 4 and four ranks with batch 1 consume the same pairs at every step, also
    when started part-way through the epoch (what a resume on another rank count relies on)."""
    n, seed, start_step = 40, 5, 3
    single = ResumableSampler(n, seed)
    single.set_epoch(2, start_step * 4)
    ranks = [ResumableSampler(n, seed, r, 4) for r in range(4)]
    for s in ranks:
        s.set_epoch(2, start_step * 1)
    one = list(single)
    split = [list(s) for s in ranks]
    for step in range(len(one) // 4):
        assert sorted(one[4 * step : 4 * step + 4]) == sorted(seq[step] for seq in split)


def _resume_config(stored_batch, stored_world, world, workers=3):
    cfg = load_config("tiny", "train.num_workers=0", f"train.batch_size={stored_batch}")
    from oaaformer.config import config_to_dict

    extra = {} if stored_world is None else {"world_size": stored_world}
    ckpt = {"config": config_to_dict(cfg), "extra": extra}
    fake_trainer = SimpleNamespace(dist=DistInfo(world_size=world))
    return Trainer._config_of(fake_trainer, ckpt, load_config("tiny", f"train.num_workers={workers}"))


def test_resume_splits_the_pairs_per_step_over_the_new_ranks():
    cfg = _resume_config(stored_batch=4, stored_world=1, world=4)
    assert cfg.train.batch_size == 1 and cfg.train.num_workers == 3
    cfg = _resume_config(stored_batch=1, stored_world=4, world=2)
    assert cfg.train.batch_size == 2
    cfg = _resume_config(stored_batch=2, stored_world=2, world=1)
    assert cfg.train.batch_size == 4


def test_resume_of_a_checkpoint_without_a_rank_count_keeps_the_per_rank_batch():
    """Written before checkpoints recorded world_size: the pairs per step are unknown, so nothing is
    split (halving a 2-rank run's batch silently would be worse)."""
    assert _resume_config(stored_batch=4, stored_world=None, world=2).train.batch_size == 4


@pytest.mark.parametrize("num_items,per_step", [(15, 8), (10, 4), (20642, 16), (5112, 16)])
def test_epoch_length_depends_on_pairs_per_step_only(num_items, per_step):
    """Also when the dataset is not a multiple of the pairs per step (ranks' shares are padded)."""
    counts = {steps_per_epoch(num_items, per_step // w, w) for w in (1, 2, 4, 8) if per_step % w == 0}
    assert counts == {num_items // per_step}


def test_resume_refuses_an_uneven_split():
    with pytest.raises(ValueError, match="4 pairs per step.*3 ranks"):
        _resume_config(stored_batch=4, stored_world=1, world=3)


def test_synthetic_epoch_length_counts_every_rank():
    from oaaformer.data import build_dataset

    cfg = load_config("tiny", "train.iterations_per_epoch=5", "train.batch_size=2")
    assert len(build_dataset(cfg, "train")) == 10
    assert len(build_dataset(cfg, "train", world_size=3)) == 30
    with pytest.raises(ValueError, match="world_size"):
        build_dataset(cfg, "train", world_size=0)


def _agree_worker(rank, init_file, results):
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2)
    try:
        fake_trainer = SimpleNamespace(dist=DistInfo(rank=rank, world_size=2, backend="gloo"), device=None)
        # only rank 0 is out of time: both must stop at this step
        results[rank] = (
            Trainer._all_ranks_agree(fake_trainer, rank == 0),
            Trainer._all_ranks_agree(fake_trainer, False),
        )
    finally:
        dist.destroy_process_group()


def test_a_time_limit_stops_every_rank_at_the_same_step(tmp_path):
    import torch.multiprocessing as mp

    manager = mp.Manager()
    results = manager.dict()
    mp.spawn(_agree_worker, args=(str(tmp_path / "init"), results), nprocs=2, join=True)
    assert dict(results) == {0: (True, False), 1: (True, False)}
