"""Training beyond one process: ``torchrun`` + DistributedDataParallel, gloo on CPU, nccl on GPU.

``python -m model_export.training.train`` runs alone when started alone, and as one of ``WORLD_SIZE`` ranks when started by
``torchrun`` (which sets ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK`` and the rendezvous address)::

    torchrun --nproc_per_node 2 -m model_export.training.train --data DATA/samples/cpu96v2 --out runs/ddp ...
    torchrun --nproc_per_node 8 -m model_export.training.train --device cuda --preset paper ...   # one GPU per rank

Every rank draws the same global batch of ``--batch`` samples (same seed) and trains on its slice
``idx[rank::world]``; DDP averages the gradients, so the optimisation is that of one process with the same
global batch (BatchNorm statistics are per rank). Rank 0 validates, logs and writes checkpoints. The wall-clock
budget is agreed between ranks every step, so all stop at the same step, and at the end the ranks compare a
digest of their weights (``ranks_identical`` in the log's ``end`` record).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Ranks:
    """This process's place: ``rank`` of ``world`` processes, ``local`` index on its machine, its device."""

    rank: int
    world: int
    local: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def setup(device: str) -> Ranks:
    """Join the process group when started by torchrun (``WORLD_SIZE`` > 1); ``device`` is "cpu" or "cuda"."""
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' asked for, but torch sees no CUDA device")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device(f"cuda:{local}" if device == "cuda" else "cpu")
    if device == "cuda":
        torch.cuda.set_device(dev)
    if world <= 1:
        return Ranks(0, 1, 0, dev)
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
    return Ranks(dist.get_rank(), dist.get_world_size(), local, dev)


def wrap(model: torch.nn.Module, ranks: Ranks) -> torch.nn.Module:
    """The module to call for training steps: DDP around ``model`` when distributed, else ``model`` itself."""
    if not ranks.distributed:
        return model
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(model, device_ids=[ranks.local] if ranks.device.type == "cuda" else None)


def any_rank(flag: bool, ranks: Ranks) -> bool:
    """True when ``flag`` is true on any rank (one all-reduce; the ranks' stop decision must agree)."""
    if not ranks.distributed:
        return flag
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0], device=ranks.device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def weights_digest(model: torch.nn.Module) -> str:
    """SHA-256 of every trainable parameter, in order (bit-exact identity of two replicas). BatchNorm running
    statistics are left out: DDP broadcasts rank 0's at every step, and rank 0 writes the checkpoints."""
    h = hashlib.sha256()
    for k, v in model.named_parameters():
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def digests(model: torch.nn.Module, ranks: Ranks) -> list[str]:
    """Every rank's :func:`weights_digest`, rank order (one element when alone)."""
    mine = weights_digest(model)
    if not ranks.distributed:
        return [mine]
    import torch.distributed as dist

    out: list[str] = [""] * ranks.world
    dist.all_gather_object(out, mine)
    return out


def barrier(ranks: Ranks) -> None:
    if ranks.distributed:
        import torch.distributed as dist

        dist.barrier()


def teardown(ranks: Ranks) -> None:
    if ranks.distributed:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


__all__ = ["Ranks", "setup", "wrap", "any_rank", "weights_digest", "digests", "barrier", "teardown"]
