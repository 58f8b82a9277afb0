"""Training on several processes: the torch.distributed set-up, the split of each batch, reductions.

The trainer (:func:`dsm_lite.train.train`) runs unchanged on one process or on many. Started by
``torchrun`` (which sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` and
``MASTER_PORT``), it joins the process group, with the ``nccl`` back end when it trains on CUDA
(one GPU per process, ``cuda:LOCAL_RANK``) and ``gloo`` on the CPU. Without those variables,
nothing here touches torch.distributed.

Every process walks the same global batches (the trainer shuffles them by seed and epoch); process ``r`` of
``W`` takes the meshes ``r, r + W, r + 2W, ...`` of each (:func:`shard`), so the ranks' shards of
a batch together are exactly that batch, whatever ``W`` is.

Used in: README.md ("Scaling up"): ``dsm-lite train --nproc N`` and ``torchrun ... -m dsm_lite.cli train``
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

__all__ = ["Context", "start", "stop", "shard", "all_sum", "ranks_where", "broadcast", "gather", "barrier",
           "SETUP_TIMEOUT"]

#: How long a collective waits for the other ranks (rank 0 may build a feature store meanwhile;
#: ``dsm-lite features`` builds it beforehand). torchrun ends the other workers as soon as one dies.
SETUP_TIMEOUT = timedelta(hours=2)


@dataclass(frozen=True)
class Context:
    """Where this process stands among the training processes.

    Attributes
    ----------
    rank, world : int
        This process's number and the number of processes (0 and 1 when training alone).
    local_rank : int
        Its number on this machine (which GPU it drives).
    backend : str or None
        "gloo" or "nccl"; None when training alone.
    owns_group : bool
        Whether :func:`start` created the process group (and :func:`stop` should end it).
    """

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    backend: str | None = None
    owns_group: bool = False

    @property
    def main(self) -> bool:
        """Rank 0: the process that writes checkpoints, logs and the progress bar."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        """Whether there are other processes to talk to."""
        return self.world > 1


def _env_int(name, default):
    value = os.environ.get(name)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name} must be an integer, got {value!r}") from None


def start(device: str = "auto") -> tuple[Context, torch.device]:
    """Join the process group of a ``torchrun`` launch, or return the single-process context.

    Parameters
    ----------
    device : {"auto", "cpu", "cuda"}
        The trainer's device setting: "auto" takes CUDA when torch sees it.

    Returns
    -------
    context : Context
    device : torch.device
        ``cuda:LOCAL_RANK`` under several CUDA processes, else ``cpu`` or ``cuda``.

    Raises
    ------
    ValueError
        For ``device="cuda"`` without CUDA, or fewer visible GPUs than processes on this machine.
    """
    if device not in ("auto", "cpu", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device='cuda' but torch sees no CUDA device; use --device cpu or auto")
    cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    world = _env_int("WORLD_SIZE", 1)
    if world <= 1 and not (dist.is_available() and dist.is_initialized()):
        return Context(), torch.device("cuda" if cuda else "cpu")
    rank, local_rank = _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    gpu = local_rank
    if cuda:
        count = torch.cuda.device_count()
        if count == 1:
            gpu = 0                  # a launcher that shows each process its own GPU (CUDA_VISIBLE_DEVICES)
        elif local_rank >= count:
            raise ValueError(f"process {rank} has LOCAL_RANK {local_rank} but this machine shows {count} GPUs: "
                             "start at most that many processes per machine")
        torch.cuda.set_device(gpu)
    owns = not dist.is_initialized()
    if owns:
        # the other ranks wait while rank 0 sets up (reads a checkpoint, builds a feature store):
        # a longer limit than torch's defaults (gloo 30 minutes, nccl 10) before a collective gives
        # up; it holds for the whole run, so a rank that hangs later is also waited for that long
        dist.init_process_group(backend="nccl" if cuda else "gloo", timeout=SETUP_TIMEOUT)
    context = Context(dist.get_rank(), dist.get_world_size(), local_rank, dist.get_backend(), owns)
    return context, torch.device(f"cuda:{gpu}" if cuda else "cpu")


def stop(context: Context) -> None:
    """End the process group if :func:`start` created it."""
    if context.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def shard(index, context: Context):
    """This rank's part of a global batch: ``index[rank::world]`` ((b,) tensor -> (b_rank,) tensor)."""
    return index[context.rank::context.world]


def _device_of(context):
    return torch.device("cuda", torch.cuda.current_device()) if context.backend == "nccl" else torch.device("cpu")


def all_sum(values, context: Context) -> list:
    """The element-wise sum over ranks of a list of numbers (float64), as a list of floats."""
    if not context.active:
        return [float(v) for v in values]
    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=_device_of(context))
    dist.all_reduce(t)
    return t.tolist()


def ranks_where(flag: bool, context: Context) -> list:
    """The ranks on which ``flag`` is true (the same list on every rank, so all take one branch)."""
    votes = all_sum([float(bool(flag)) if r == context.rank else 0.0 for r in range(context.world)], context)
    return [r for r, v in enumerate(votes) if v > 0]


def broadcast(obj, context: Context):
    """Rank 0's ``obj`` on every rank (pickled; for set-up data, not for tensors in the loop)."""
    if not context.active:
        return obj
    box = [obj if context.main else None]
    dist.broadcast_object_list(box, src=0, device=_device_of(context))
    return box[0]


def gather(obj, context: Context) -> list:
    """Every rank's ``obj``, in rank order, on every rank."""
    if not context.active:
        return [obj]
    out = [None] * context.world
    dist.all_gather_object(out, obj)
    return out


def barrier(context: Context) -> None:
    """Wait until every rank gets here."""
    if context.active:
        dist.barrier()
