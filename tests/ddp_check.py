"""Run by tests/test_sparsity.py under torchrun (2 CPU processes, gloo): DistributedDataParallel training
with lit.sparsity; rank 0 writes whether the ranks' parameters stayed bit-identical."""
import json
import sys

import torch
import torch.distributed as dist
import torch.nn.functional as F
from test_sparsity import ResNetLike
from torch import nn

from lit.sparsity import ChannelSparsity


def main(out: str) -> None:
    dist.init_process_group("gloo")
    rank = dist.get_rank()
    torch.manual_seed(0)  # the same init on every rank, as DDP expects
    model = ResNetLike()
    ddp = nn.parallel.DistributedDataParallel(model)
    sparsity = ChannelSparsity(ddp, torch.randn(1, 3, 8, 8), target_macs=0.5, total_steps=60)
    generator = torch.Generator().manual_seed(rank)  # each rank its own data
    x = torch.randn(8, 3, 8, 8, generator=generator)
    optimizer = torch.optim.Adam(ddp.parameters(), lr=1e-2)
    for _ in range(60):
        optimizer.zero_grad()
        F.mse_loss(ddp(x), x[:, :2] * 0.5).backward()
        optimizer.step()
        sparsity.step()
    zero_classes = sparsity.summary().zero_classes  # on every rank: none may leave while another still works
    flat = torch.cat([p.detach().flatten() for p in model.parameters()])
    gathered = [torch.empty_like(flat) for _ in range(dist.get_world_size())]
    dist.all_gather(gathered, flat)
    if rank == 0:
        with open(out, "w") as f:
            json.dump({"identical": all(torch.equal(gathered[0], g) for g in gathered),
                       "zeros": int((flat == 0).sum()), "zero_classes": zero_classes}, f)
    dist.barrier()  # a rank tearing gloo down while its peer still writes was seen to abort (SIGABRT) in CI
    dist.destroy_process_group()


if __name__ == "__main__":
    main(sys.argv[1])
