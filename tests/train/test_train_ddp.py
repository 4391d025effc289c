"""Two-process DDP over gloo on the CPU: the ranks end with identical weights and banks, and a
chunk stopped by the clock stops every rank at the same step."""

import os
import socket
import warnings

import torch
import torch.distributed as dist
import torch.multiprocessing as mp


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, out: str) -> None:
    warnings.filterwarnings("ignore", category=RuntimeWarning)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    from nbf.train import Trainer
    from train_fixtures import CachedSamples, tiny_config

    try:
        tr = Trainer(tiny_config(steps=2, checkpoint_every=2), os.path.join(out, "run"),
                     dataset=CachedSamples(32, 8), show_progress=False)
        tr.run()
        torch.save({"params": {k: v for k, v in tr.net.named_parameters()},
                    "bank": tr.bank.state_dict()}, os.path.join(out, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


def test_two_ranks_stay_identical(tmp_path):
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    a = torch.load(tmp_path / "rank0.pt", weights_only=False)
    b = torch.load(tmp_path / "rank1.pt", weights_only=False)
    for part in ("params", "bank"):
        assert a[part].keys() == b[part].keys()
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), (part, k)
    # the bank moved from its seeded start, by statistics of both ranks' images
    from nbf.model import FeatureBank
    start = FeatureBank(100, 4, 8, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(start.features, a["bank"]["features"])
    assert (tmp_path / "run" / "last.ckpt").is_file()


def _chunk_worker(rank: int, world: int, port: int, out: str) -> None:
    warnings.filterwarnings("ignore", category=RuntimeWarning)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    from nbf.train import Trainer
    from train_fixtures import CachedSamples, tiny_config

    try:
        tr = Trainer(tiny_config(steps=6, log_every=2, checkpoint_every=6),
                     os.path.join(out, "run"), dataset=CachedSamples(32, 8), show_progress=False)
        # the two clocks disagree: rank 0's time is up at once, rank 1's never. Rank 0 decides
        # at the first log step; a rank that stopped on its own clock would leave the other
        # waiting in an all-reduce (until gloo's timeout)
        tr.run(stop_after_s=1e-9 if rank == 0 else 1e9)
        torch.save({"step": tr.step}, os.path.join(out, f"chunk{rank}.pt"))
    finally:
        dist.destroy_process_group()


def test_a_chunk_stops_every_rank_at_rank_0s_step(tmp_path):
    mp.spawn(_chunk_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    steps = [torch.load(tmp_path / f"chunk{r}.pt")["step"] for r in (0, 1)]
    assert steps == [2, 2], steps  # the first log step, of six
    from nbf.train.checkpoint import load_checkpoint
    assert load_checkpoint(tmp_path / "run" / "last.ckpt")["step"] == 2
