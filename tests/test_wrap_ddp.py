"""A wrapped backbone trains under DistributedDataParallel: two gloo processes on CPU.

``find_unused_parameters=False``: every trainable parameter (backbone and adapters) must receive a
gradient in every step, or DDP's reducer fails. The test checks that the step runs, that the DDP
gradient is the mean of the two processes' local gradients, and that both end with equal weights.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

WORLD = 2


def _model(seed: int):
    import timm

    from fopasm.wrap import wrap

    torch.manual_seed(seed)
    # num_classes=0: no classifier, so every backbone parameter takes part in the loss
    return wrap(timm.create_model("pvt_v2_b0", num_classes=0), num_views=3, aux_path="downsample", drop=0.0)


def _loss(model, views: torch.Tensor) -> torch.Tensor:
    out = model(views)
    return sum(f.square().mean() for f in out.center) + out.reg_loss


def _worker(rank: int, out_dir: str, port: int) -> None:
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel as DDP

    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=WORLD)
    try:
        model = _model(seed=0)
        with torch.no_grad():  # a non-identity wrap, so every adapter gradient is non-trivial
            for p in model.adapters.parameters():
                p.add_(0.05)
        views = torch.rand(2, 3, 3, 64, 64, generator=torch.Generator().manual_seed(100 + rank))
        # the local gradient of this rank's batch, without DDP
        _loss(model, views).backward()
        local = torch.cat([p.grad.flatten() for p in model.parameters()])
        model.zero_grad(set_to_none=True)
        gathered = [torch.empty_like(local) for _ in range(WORLD)]
        dist.all_gather(gathered, local)

        ddp = DDP(model, find_unused_parameters=False)
        optim = torch.optim.SGD(ddp.parameters(), lr=0.1)
        _loss(ddp, views).backward()
        synced = torch.cat([p.grad.flatten() for p in model.parameters()])
        optim.step()
        weights = torch.cat([p.detach().flatten() for p in model.parameters()])
        all_w = [torch.empty_like(weights) for _ in range(WORLD)]
        dist.all_gather(all_w, weights)
        result = {
            "grad_is_mean": bool(torch.allclose(synced, torch.stack(gathered).mean(0), rtol=1e-4, atol=1e-6)),
            "ranks_differ_locally": bool(not torch.allclose(gathered[0], gathered[1])),
            "weights_equal": bool(torch.equal(all_w[0], all_w[1])),
            "adapter_grads": sum(int(p.grad is not None) for p in model.adapters.parameters()),
            "adapter_params": len(list(model.adapters.parameters())),
        }
        Path(out_dir, f"rank{rank}.json").write_text(json.dumps(result))
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_training_step_on_gloo(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, __file__, str(tmp_path)], capture_output=True, text=True, timeout=120,
                          check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for rank in range(WORLD):
        result = json.loads((tmp_path / f"rank{rank}.json").read_text())
        assert result["grad_is_mean"] and result["ranks_differ_locally"] and result["weights_equal"], result
        assert result["adapter_grads"] == result["adapter_params"]


if __name__ == "__main__":
    import torch.multiprocessing as mp

    mp.spawn(_worker, args=(sys.argv[1], _free_port()), nprocs=WORLD, join=True)
