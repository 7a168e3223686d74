"""Command-line behaviour of the example scripts: errors read like a tool's, not a crash.

A bad flag, a missing or wrongly laid-out ``--data-root``, an unreadable file or a diverging run ends
the script with one line ``error: ...`` on stderr, naming the flag or the path and what was expected,
and exit status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

import torch

from fopasm import FoPASMError

from .errors import NonFiniteLossError

__all__ = ["ArgumentParser", "EXIT_USAGE", "add_common_args", "check_args", "run_main"]

EXIT_USAGE = 2
#: What a user can cause and fix: bad values, missing or unreadable files, a diverged run.
USER_ERRORS: tuple[type[BaseException], ...] = (FoPASMError, ValueError, OSError, NonFiniteLossError)


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line, ``error: ... (see PROG --help)``, exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"error: {message} (see {self.prog} --help)\n")


def _one_line(err: BaseException) -> str:
    text = str(err) or type(err).__name__
    if isinstance(err, OSError) and err.filename is not None and str(err.filename) not in text:
        text = f"{err.filename}: {text}"
    return " ".join(text.split())


def run_main(main: Callable[[Sequence[str] | None], Any], argv: Sequence[str] | None = None) -> int:
    """Run a script's ``main(argv)``; turn what a user can fix into one ``error:`` line and exit status 2.

    Errors of the kinds in :data:`USER_ERRORS` are reported without a traceback unless ``--debug`` is
    among the arguments; anything else (a bug) keeps its traceback. Ctrl-C exits 130 with one line.

    Returns:
        The exit status: ``main``'s own when it returns an int (e.g. 1: some inputs skipped), else 0;
        2 (a user error) or 130 (interrupted).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        status = main(argv)
    except KeyboardInterrupt:
        if debug:
            raise
        print("error: interrupted; the last finished epoch is in <out>/last.pt (continue with --resume)",
              file=sys.stderr)
        return 130
    except USER_ERRORS as err:
        if debug:
            raise
        print(f"error: {_one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    return status if isinstance(status, int) else 0


def add_common_args(parser: argparse.ArgumentParser) -> None:
    """Add the flags both scripts share. Defaults left as None are filled per recipe by the script."""
    g = parser.add_argument_group("data")
    g.add_argument("--data-root", type=Path, default=None,
                   help="root of the real dataset; without it (or with --synthetic) a synthetic set is rendered")
    g.add_argument("--synthetic", action="store_true", help="train on the rendered synthetic set even with --data-root")
    g.add_argument("--num-samples", type=int, default=None,
                   help="synthetic training samples (the evaluation split gets a quarter, at least 4)")
    g.add_argument("--data-seed", type=int, default=0, help="seed of the synthetic scenes (kept apart from --seed)")
    g.add_argument("--data-cache", type=Path, default=None,
                   help="where rendered synthetic sets are cached (default <out>/../data)")
    g.add_argument("--size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="training crop (real data) or rendered size (synthetic)")
    g.add_argument("--workers", type=int, default=0, help="DataLoader worker processes per rank")

    g = parser.add_argument_group("model")
    g.add_argument("--model", choices=("lfx", "cmnext", "center"), default="lfx",
                   help="lfx: CMNeXt + FoP-ASM; cmnext: FoP-ASM off; center: MiT alone on the center view")
    g.add_argument("--variant", default=None, help="MiT size b0..b5 (default b2 on real data, b0 on synthetic)")
    g.add_argument("--pretrained", type=Path, default=None, help="MiT weights for the camera branch: SegFormer's mit_bX.pth, a transformers "
                   "nvidia/mit-bX file or save_pretrained folder")
    g.add_argument("--released-cmnext", action="store_true",
                   help="reproduce DELIVER's released CMNeXt, on which the paper's LFX numbers were most likely "
                        "trained: its restore step reshapes the channels-first view maps as channels-last "
                        "(bug_compat) and every camera LayerNorm has eps 1e-5. Default: the restore step fixed "
                        "and official SegFormer's/timm's camera eps (1e-6 in blocks and stage norms)")
    g.add_argument("--gamma-init", type=float, default=0.0, help="FoP-ASM gamma's initial value (0: identity at init)")
    g.add_argument("--gamma-lr-mult", type=float, default=1.0, help="learning-rate multiplier of the FoP-ASM gammas")
    g.add_argument("--gamma-warmup", type=int, default=0, metavar="STEPS",
                   help="hold the FoP-ASM gammas at --gamma-init for the first STEPS steps (their learning rate 0), "
                        "so the blocks train before gamma can turn them down")
    g.add_argument("--reg-weight", type=float, default=1.0, help="lambda of the FoP-ASM subspace regularization")
    g.add_argument("--checkpoint-blocks", action="store_true",
                   help="recompute each FoP-ASM block in backward instead of keeping its intermediate tensors "
                        "(activation checkpointing; the same results, dropout draws included): less memory on the "
                        "path GPUs take, one more forward of the blocks a step (see --dry-run)")

    g = parser.add_argument_group("optimisation")
    g.add_argument("--epochs", type=int, default=None, help="training epochs (the schedule spans all of them)")
    g.add_argument("--max-steps", type=int, default=None,
                   help="stop after this many optimizer steps in all (smoke tests; the schedule still spans --epochs)")
    g.add_argument("--batch-size", type=int, default=None, help="samples per batch per process")
    g.add_argument("--accumulate", type=int, default=1, metavar="N",
                   help="one optimizer step every N batches, their gradients summed (each loss / N): the effective "
                        "batch is N x --batch-size x processes (the paper's 4 GPUs x 1 on one GPU: --batch-size 1 "
                        "--accumulate 4); the schedule, --max-steps and --warmup count optimizer steps")
    g.add_argument("--lr", type=float, default=None, help="AdamW learning rate")
    g.add_argument("--weight-decay", type=float, default=0.01, help="AdamW weight decay (never on 1-D parameters)")
    g.add_argument("--warmup", type=int, default=None, help="linear warm-up iterations before the poly decay")
    g.add_argument("--clip-grad", type=float, default=0.0, help="gradient-norm clipping (0: off)")
    g.add_argument("--amp", nargs="?", const="auto", default="off", choices=("off", "auto", "bf16", "fp16"),
                   help="mixed precision: bare --amp = bf16 on CPU, bf16 (or fp16 + GradScaler) on GPU")
    g.add_argument("--compile", nargs="?", const="inductor", default=None, metavar="BACKEND",
                   help="train through torch.compile (bare --compile: backend inductor; see "
                        "torch.compiler.list_backends()). The first step compiles, minutes on a CPU; evaluation "
                        "runs eagerly; checkpoints are the same with or without it")

    g = parser.add_argument_group("run")
    g.add_argument("--out", type=Path, default=None, help="output folder: checkpoints, metrics.jsonl, figures")
    g.add_argument("--resume", nargs="?", const="auto", default=None, metavar="CKPT",
                   help="continue from CKPT (bare --resume: <out>/last.pt)")
    g.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (under torchrun: LOCAL_RANK's GPU)")
    g.add_argument("--seed", type=int, default=0, help="seed of initialisation, dropout and data order")
    g.add_argument("--threads", type=int, default=1,
                   help="CPU threads per process (default 1: stable on small shared machines; 0 = torch's default)")
    g.add_argument("--eval-every", type=int, default=None, help="evaluate every N epochs (and after the last step)")
    g.add_argument("--num-figures", type=int, default=4, help="validation samples drawn in the prediction figure (0: no prediction/marker figures)")
    g.add_argument("--debug", action="store_true", help="show the traceback of an error instead of one line")
    g.add_argument("--dry-run", nargs="?", const="auto", default=None, choices=("auto", "cuda", "cpu"),
                   help="estimate the peak memory of a training step at these settings (per process, float32) on "
                        "PyTorch's meta device, print it and exit: no data read or rendered, nothing written, no GPU "
                        "needed (bare --dry-run: the device --device picks; see lfx/memory.py for what it counts)")
    g.add_argument("--fit-memory", type=float, default=None, metavar="GIB",
                   help="with --dry-run: also find the largest --batch-size whose estimated peak fits in GIB GiB per "
                        "process, and each --views set's (or count's) peak at --batch-size")


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Flag checks both scripts share, before anything is read or written (``parser.error``: exit 2)."""
    if args.data_root is not None and not Path(args.data_root).is_dir():
        what = "is a file" if Path(args.data_root).exists() else "does not exist"
        parser.error(f"--data-root {args.data_root} {what}; expected the dataset's root folder")
    if args.pretrained is not None and not Path(args.pretrained).exists():
        parser.error(f"--pretrained {args.pretrained} does not exist; expected a MiT checkpoint (mit_b2.pth, a "
                     "transformers file or save_pretrained folder)")
    if args.resume not in (None, "auto") and not Path(args.resume).is_file():
        parser.error(f"--resume {args.resume} is not a file; expected a last.pt/best.pt of an earlier run")
    for name in ("epochs", "batch_size", "eval_every", "num_samples", "max_steps", "accumulate"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.lr is not None and not args.lr > 0:
        parser.error(f"--lr must be > 0, got {args.lr}")
    if args.compile is not None:
        backends = torch.compiler.list_backends(exclude_tags=())
        if args.compile not in backends:
            parser.error(f"--compile {args.compile} is not a torch.compile backend here; expected one of "
                         f"{', '.join(torch.compiler.list_backends())} (or a debugging one, e.g. aot_eager or eager)")
    if args.fit_memory is not None and (args.dry_run is None or not args.fit_memory > 0):
        parser.error(f"--fit-memory takes a positive size in GiB and goes with --dry-run; got --fit-memory "
                     f"{args.fit_memory}" + ("" if args.dry_run else " without --dry-run"))
    if args.model != "lfx" and (args.gamma_init != 0.0 or args.reg_weight != 1.0 or args.checkpoint_blocks):
        parser.error(f"--gamma-init, --reg-weight and --checkpoint-blocks set FoP-ASM, which --model {args.model} "
                     "does not have")
