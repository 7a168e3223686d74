"""benchmarks/bench_vs_deliver.py without a DELIVER checkout (it skips), its argument errors, and the
auxiliary branch's layouts: the channels-last maps it keeps for speed give the values NCHW maps give.

With ``DELIVER=/path/to/checkout`` set, the weight mapping is checked against DELIVER's CMNeXt-B2 too.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lfx.cmnext import ChannelLayerNorm, PatchEmbedParallel, PerViewLayerNorm, PPXBlock, SelfQueryHub

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "bench_vs_deliver.py"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=120)


def test_without_deliver_it_says_so_in_one_line_and_exits_0() -> None:
    out = run()
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().count("\n") == 0 and "skipped" in out.stdout and "--deliver" in out.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["--repeats", "0"], "--repeats"),
        (["--views", "7"], "--views must be 2..5"),
        (["--deliver", "/nonexistent/deliver"], "no semseg/models/cmnext.py"),
    ],
)
def test_argument_errors_name_the_argument(args: list[str], message: str) -> None:
    out = run(*args)
    assert out.returncode != 0
    assert message in out.stderr


def channels_last_views(x: torch.Tensor) -> torch.Tensor:
    """The same (b, a, c, h, w) values with each view stored (h, w, c)."""
    return x.movedim(2, -1).contiguous().movedim(-1, 2)


def test_aux_modules_give_the_same_values_for_nchw_and_channels_last_maps() -> None:
    torch.manual_seed(0)
    x = torch.randn(2, 3, 16, 9, 11)
    xl = channels_last_views(x)
    for module in (PerViewLayerNorm(16, 4), PatchEmbedParallel(16, 24, 4), SelfQueryHub(16, 4)):
        with torch.no_grad():
            module.eval()
            a, b = module(x), module(xl)
        for u, v in zip(a if isinstance(a, tuple) else (a,), b if isinstance(b, tuple) else (b,)):
            torch.testing.assert_close(u, v, rtol=1e-5, atol=1e-5)
    for module in (ChannelLayerNorm(16), PPXBlock(16)):
        module.eval()
        with torch.no_grad():
            torch.testing.assert_close(module(x[:, 0]), module(xl[:, 0]), rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not os.environ.get("DELIVER"), reason="set DELIVER=/path/to/a DELIVER checkout")
def test_rebuild_with_released_semantics_matches_deliver() -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_vs_deliver as bench

    models = bench.build_models(bench.import_deliver(Path(os.environ["DELIVER"])), 5, torch.device("cpu"))
    x = torch.randn(1, 5, 3, 64, 96)
    with torch.no_grad():
        ref = bench.logits("deliver", models["deliver"].eval(), x)
        out = bench.logits("cmnext_released", models["cmnext_released"].eval(), x)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)
