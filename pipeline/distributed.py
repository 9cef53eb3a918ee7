"""Distributed training under torchrun: the process group, this process's rank, collectives, synchronised
BatchNorm, DDP wrapping and the data-order sampler.

Under ``torchrun --nproc_per_node=N`` (env ``WORLD_SIZE`` > 1) ``init_distributed`` joins the process group
(gloo on CPU, nccl on CUDA, where each rank runs on ``cuda:LOCAL_RANK``). BatchNorm is synchronised across
ranks (statistics of the global batch: ``nn.SyncBatchNorm`` on CUDA, ``CPUSyncBatchNorm`` on CPU, where
``nn.SyncBatchNorm`` is unsupported), so N ranks compute what one process with the same global batch computes
(up to floating-point summation order). With one process every helper here is a no-op.
"""
from __future__ import annotations

import inspect
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel as DDP
from torch.utils.data import Dataset
from torch.utils.data.distributed import DistributedSampler

from models.stereo import channels_last as to_channels_last


@dataclass(frozen=True)
class DistInfo:
    """This process's place in the job: ``rank`` of ``world_size``, ``local_rank`` on its machine."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed() -> tuple[DistInfo, bool]:
    """Join the torchrun process group if ``WORLD_SIZE`` > 1. Returns (info, whether we initialised it: then
    ``cleanup(True)`` leaves it)."""
    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0))), False
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo(), False
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        torch.cuda.set_device(local)
        dist.init_process_group("nccl", device_id=torch.device("cuda", local))
    else:
        dist.init_process_group("gloo")
    return DistInfo(rank, world, local), True


def cleanup(owned: bool) -> None:
    """Leave the process group if ``init_distributed`` created it."""
    if owned and dist.is_initialized():
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def broadcast_object(obj, info: DistInfo):
    """Rank 0's ``obj`` on every rank (picklable objects)."""
    if not info.enabled:
        return obj
    box = [obj if info.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def all_reduce_mean(x: torch.Tensor, world_size: int) -> torch.Tensor:
    """The mean of ``x`` over the ``world_size`` ranks (in place; ``x`` itself with one process)."""
    if world_size > 1:
        dist.all_reduce(x)
        x /= world_size
    return x


def make_sampler(dataset: Dataset, info: DistInfo, seed: int) -> DistributedSampler:
    """This rank's share of a seeded shuffle (also with one process, so that the data order depends on
    ``seed`` and the epoch only, never on an RNG stream; call ``set_epoch``). Incomplete batches are dropped."""
    return DistributedSampler(dataset, num_replicas=info.world_size, rank=info.rank, shuffle=True, seed=seed,
                              drop_last=True)


class _AllReduceSum(torch.autograd.Function):
    """Differentiable all-reduce (sum): every rank's output depends on every rank's input, so the
    gradient is the all-reduced sum of the output gradients."""

    @staticmethod
    def forward(ctx, x):
        x = x.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(x)
        return x

    @staticmethod
    def backward(ctx, grad):
        return _AllReduceSum.apply(grad)


class _CPUSyncStats:
    """The forward of a BatchNorm whose training statistics are those of the GLOBAL batch across all ranks, for
    CPU (gloo) where ``nn.SyncBatchNorm`` is unsupported, for 2-D and 3-D inputs alike. Sums travel through a
    differentiable all-reduce, so gradients flow across ranks exactly as in one process. Two passes (mean, then
    centred sum of squares) for accuracy. Outside DDP training it is the plain BatchNorm (same state-dict keys)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        all_reduce = _AllReduceSum.apply
        if x.dtype in (torch.bfloat16, torch.float16):  # under autocast: statistics in float32, as BatchNorm
            x = x.float()
        c = x.shape[1]
        dims = (0, *range(2, x.ndim))
        shape = (1, c) + (1,) * (x.ndim - 2)
        n_local = x.numel() // c
        s = all_reduce(torch.cat([x.sum(dim=dims), x.new_tensor([float(n_local)])]))
        n = s[c].detach()
        mean = s[:c] / n
        xc = x - mean.view(shape)
        var = all_reduce((xc * xc).sum(dim=dims)) / n
        y = xc * torch.rsqrt(var + self.eps).view(shape)
        if self.affine:
            y = y * self.weight.view(shape).to(y.dtype) + self.bias.view(shape).to(y.dtype)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * (n / max(n - 1, 1)), alpha=m)
        return y


class CPUSyncBatchNorm(_CPUSyncStats, nn.BatchNorm2d):
    """BatchNorm2d with global-batch statistics under CPU DDP (``_CPUSyncStats``)."""


class CPUSyncBatchNorm3d(_CPUSyncStats, nn.BatchNorm3d):
    """BatchNorm3d (the match network's volume) with global-batch statistics under CPU DDP (``_CPUSyncStats``)."""


def convert_sync_bn(module: nn.Module, device: torch.device) -> nn.Module:
    """Replace every BatchNorm2d / BatchNorm3d by a synchronised one (SyncBatchNorm on CUDA, CPUSyncBatchNorm /
    CPUSyncBatchNorm3d on CPU)."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    for name, child in module.named_children():
        kind = {nn.BatchNorm2d: CPUSyncBatchNorm, nn.BatchNorm3d: CPUSyncBatchNorm3d}.get(type(child))
        if kind is not None:
            ref = child.running_mean if child.running_mean is not None else child.weight
            new = kind(child.num_features, child.eps, child.momentum, child.affine,
                       child.track_running_stats, device=ref.device, dtype=ref.dtype)
            new.load_state_dict(child.state_dict())
            setattr(module, name, new)
        else:
            convert_sync_bn(child, device)
    return module


def wrap_model(model: nn.Module, device: torch.device, info: DistInfo, *, sync_bn: bool = True,
               channels_last: bool = False) -> nn.Module:
    """Move to ``device`` (channels_last on CUDA, and where asked) and, when distributed, synchronise BatchNorm
    (``sync_bn``) and wrap in DistributedDataParallel."""
    if info.enabled and sync_bn:
        model = convert_sync_bn(model, device)
    model = model.to(device)
    if device.type == "cuda" or channels_last:
        model = to_channels_last(model)
    if info.enabled:

        # with synchronised BN every rank holds the same BN statistics: no per-forward buffer broadcast
        sync = {("forward_sync_buffers" if "forward_sync_buffers" in inspect.signature(DDP).parameters
                 else "broadcast_buffers"): not sync_bn}
        model = DDP(model, device_ids=[device.index] if device.type == "cuda" else None, **sync)
    return model


def unwrap(model: nn.Module) -> nn.Module:
    """The network inside a DDP wrapper (or the network itself)."""
    return getattr(model, "module", model)


__all__ = ["CPUSyncBatchNorm", "CPUSyncBatchNorm3d", "DistInfo", "all_reduce_mean", "barrier", "broadcast_object", "cleanup",
           "convert_sync_bn", "init_distributed", "make_sampler", "unwrap", "wrap_model"]
