"""FoP-ASM on one GPU, in one run of at most 8 minutes: the block, the whole models, their operators.

    python benchmarks/gpu_suite.py [--device cuda] [--budget-s 450] [--out DIR] [--sections SECTION ...]
    python benchmarks/gpu_suite.py --smoke --out /tmp/suite   # the same code on the CPU, tiny sizes (~1.5 min)

Sections, in this order (each written to ``results/gpu_<device name>.{md,json}`` as it finishes, so a
run cut short keeps what it measured):

1. ``block``: one FoP-ASM block (4 auxiliary views, batch 1) against its GEMMs (``bench_block.GemmFloor``:
   the five 1x1 projections alone) at MiT-B2's four stage sizes for 480x640; forward (eval, no grad)
   and forward+backward (train, dropout on); CUDA events, medians of alternating runs.
2. ``models_fp32``: LFX vs CMNeXt (B2 and B4, 480x640, 5 views, batch 1 and 2): forward latency
   (inference: eval, no grad, ``need_loss=False``), training step (forward, backward, the main job's
   AdamW: ``lfx.optim.build_optimizer``, fused where PyTorch has the kernel) and peak
   ``max_memory_allocated`` above the memory in use before the run; alternating runs
   (``_common.time_alternating``); ratios LFX/CMNeXt are medians of the per-round ratios. Beside the
   first variant's memory, the training scripts' ``--dry-run`` estimate of it (``lfx.memory``), and that
   variant's fp32 training step with ``--checkpoint-blocks`` too (``FoPASM(checkpoint=True)``: time and memory
   against CMNeXt, to decide whether GPUs should checkpoint the blocks by default).
3. ``ops``: aten operators that are not views (``bench_dispatch.count_ops``) and device kernels
   (``torch.profiler``'s device events) of one forward (as in 2) and one forward+backward, fp32 eager, batch 1.
4. ``models_bf16``, ``models_fp16``: section 2 under autocast (fp16 training with a GradScaler).
5. ``compiled_fp32``, ``compiled_bf16``: forward and training step of ``torch.compile``d models at
   batch 1 (no memory figures), compile time apart, and the compiled logits' largest difference from eager.

``--budget-s`` is checked before every unit of work: a unit whose estimated time (the last like unit's
time, else a guess) does not fit is skipped and recorded as skipped. ``--sections`` runs only the sections
named (a rerun of one that failed, say); the others are written as not selected. ``--smoke`` shares its
sections out among ``--jobs`` processes (default 2: most of its time is Dynamo tracing the two compiled
sections, ~1 min each on a 2-core CPU) and merges their results; a timed run always takes one.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from contextlib import nullcontext
from functools import partial
from pathlib import Path

import _common
import torch
import torch.nn.functional as F
from _common import machine, markdown_table, peak_memory_of, time_alternating, write_results
from bench_block import STAGES, GemmFloor, block_train_step
from bench_overhead import build
from lfx.memory import estimate_training_memory
from lfx.optim import build_optimizer

from fopasm import FoPASM

DTYPES = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
SECTIONS = ["block", "models_fp32", "ops", "models_bf16", "models_fp16", "compiled_fp32", "compiled_bf16"]
FULL = {"size": (480, 640), "views": 5, "variants": ["b2", "b4"], "batches": [1, 2], "stages": STAGES,
        "repeats": 10, "warmup": 3, "backend": "inductor", "guess_s": {"compiled": 150.0}}
# MiT-B0 at 64x64: its stage maps 16x16 .. 2x2, channels 32/64/160/256. Compile backend "eager": Dynamo's
# capture alone (graph breaks, guards, the block's path under tracing), about 17 s per model here against
# 50 s for "aot_eager"; tests/test_compile_lfx.py checks AOT autograd's graphs against eager.
SMOKE = {"size": (64, 64), "views": 5, "variants": ["b0"], "batches": [1], "repeats": 2, "warmup": 1,
         "stages": [(32, 16, 16), (64, 8, 8), (160, 4, 4), (256, 2, 2)], "backend": "eager",
         "guess_s": {"compiled": 20.0}}
CLASSES = 14


class Budget:
    """Seconds left for the run; each unit runs only if its estimate fits."""

    def __init__(self, seconds: float, guesses: dict[str, float]) -> None:
        self.start, self.seconds, self.last = time.perf_counter(), seconds, dict(guesses)

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def fits(self, kind: str) -> bool:
        return self.elapsed() + self.last.get(kind, 0.0) <= self.seconds

    def took(self, kind: str, seconds: float) -> None:
        self.last[kind] = seconds


def event_times(fns: dict, *, repeats: int, warmup: int, device: torch.device) -> dict[str, dict]:
    """Alternating runs timed with CUDA events (kernel time on the stream); on the CPU ``time_alternating``."""
    if device.type != "cuda":
        return time_alternating(fns, repeats=repeats, warmup=warmup, device=device)
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    names, times = list(fns), {name: [] for name in fns}
    for r in range(repeats):
        marks = []
        for name in names[r % len(names):] + names[:r % len(names)]:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fns[name]()
            end.record()
            marks.append((name, start, end))
        torch.cuda.synchronize(device)
        for name, start, end in marks:
            times[name].append(start.elapsed_time(end) / 1e3)
    return {name: {"median": statistics.median(t), "min": min(t), "all": t} for name, t in times.items()}


def paired_ratio(result: dict, a: str, b: str) -> float:
    """Median of the per-round ratios a/b: adjacent runs, so slow drift cancels."""
    return statistics.median(x / y for x, y in zip(result[a]["all"], result[b]["all"]))


def block_unit(shape, cfg, device) -> dict:
    c, h, w = shape
    torch.manual_seed(0)
    block = FoPASM(c, device=device)
    with torch.no_grad():
        block.gamma.fill_(0.5)  # gamma != 0: the update is really computed
    center = torch.randn(1, c, h, w, device=device)
    views = cfg["views"]
    aux = torch.randn(1, views - 1, c, h, w, device=device)
    timing = partial(event_times, repeats=cfg["repeats"], warmup=cfg["warmup"], device=device)
    block.eval()
    with torch.no_grad():
        fwd = timing({"fopasm": partial(block, center, aux),
                      "gemms": GemmFloor(block, views, h * w, device, grad=False).forward})
    block.train()
    inputs = (center.clone().requires_grad_(), aux.clone().requires_grad_())
    grads = (torch.randn_like(center), torch.randn_like(aux))
    train = timing({"fopasm": partial(block_train_step, block, *inputs, grads),
                    "gemms": GemmFloor(block, views, h * w, device, grad=True).train_step})
    return {"shape": f"{c}x{h}x{w}", "forward": fwd, "train": train,
            "forward_ratio": paired_ratio(fwd, "fopasm", "gemms"), "train_ratio": paired_ratio(train, "fopasm", "gemms")}


def batch_of(cfg, batch: int, device):
    torch.manual_seed(1)
    x = torch.randn(batch, cfg["views"], 3, *cfg["size"], device=device)
    return x, torch.randint(0, CLASSES, (batch, *cfg["size"]), device=device)


def forward_fn(model, x, dtype):
    def run():
        model.eval()
        with torch.no_grad(), autocast(x.device, dtype):
            return model(x, need_loss=False)  # inference: no regularization loss
    return run


def train_fn(model, owner, x, target, dtype):
    """One training step: forward (under autocast), loss, backward, AdamW; fp16 with a GradScaler.

    ``owner``: the eager module whose parameters ``model`` runs (itself, or what was compiled); the
    optimizer is the main job's (:func:`lfx.optim.build_optimizer`: fused where PyTorch has the kernel).
    """
    opt = build_optimizer(owner, lr=1e-5, weight_decay=0.01)
    scaler = torch.amp.GradScaler(x.device.type) if dtype == torch.float16 else None

    def run():
        model.train()
        with autocast(x.device, dtype):
            out = model(x)
        loss = F.cross_entropy(out.logits.float(), target) + out.reg_loss
        opt.zero_grad(set_to_none=True)
        if scaler is None:
            loss.backward()
            opt.step()
        else:
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
    return run


def autocast(device, dtype):
    return nullcontext() if dtype is None else torch.autocast(device.type, dtype=dtype)


def models_unit(variant, batch, dtype, cfg, device, compiled: bool = False) -> dict:
    """LFX vs CMNeXt: forward, training step, peak memory (and compile time when ``compiled``)."""
    x, target = batch_of(cfg, batch, device)
    # fp32 eager on the first variant: LFX with --checkpoint-blocks too (training step and its memory)
    checkpointed = not compiled and dtype is None and variant == cfg["variants"][0]
    eager = {name: build(name, variant, cfg["views"], device)
             for name in ("lfx", "cmnext", *(("lfx-ckpt",) if checkpointed else ()))}
    row = {"variant": variant, "batch": batch}
    if compiled:
        models = {name: torch.compile(m, backend=cfg["backend"]) for name, m in eager.items()}
        row["compile_s"], row["max_abs_diff_vs_eager"] = {}, {}
        for name, m in models.items():
            want = forward_fn(eager[name], x, dtype)()
            t0 = time.perf_counter()
            got = forward_fn(m, x, dtype)()
            row["max_abs_diff_vs_eager"][name] = (got.logits.float() - want.logits.float()).abs().max().item()
            train_fn(m, eager[name], x, target, dtype)()
            _common.sync(device)
            row["compile_s"][name] = time.perf_counter() - t0  # the first forward and training step
    else:
        models = eager
    timing = partial(time_alternating, repeats=cfg["repeats"], warmup=cfg["warmup"], device=device)
    forwards = {n: forward_fn(m, x, dtype) for n, m in models.items() if n != "lfx-ckpt"}  # (no grad: no checkpoint)
    fwd = timing(forwards)
    steps = {n: train_fn(m, eager[n], x, target, dtype) for n, m in models.items()}
    train = timing(steps)
    row.update(forward=fwd, train=train, forward_ratio=paired_ratio(fwd, "lfx", "cmnext"),
               train_ratio=paired_ratio(train, "lfx", "cmnext"))
    if checkpointed:
        row["ckpt_train_ratio"] = paired_ratio(train, "lfx-ckpt", "cmnext")
    if not compiled:
        row["memory"] = {mode: {n: peak_memory_of(fn, device) for n, fn in fns.items()}
                         for mode, fns in (("forward", forwards), ("train", steps))}
        if checkpointed:  # the --dry-run estimate beside the measured memory
            row["estimate"] = {n: estimate_step(n, variant, batch, cfg, device) for n in models}
    return row


def checkpointed_cells(r: dict) -> list[str]:
    """The LFX ``--checkpoint-blocks`` columns of a models row (empty cells where it was not run)."""
    if "ckpt_train_ratio" not in r:
        return ["", ""]
    return [f"{r['ckpt_train_ratio']:.3f}", memory_ratio(r["memory"]["train"], "lfx-ckpt")]


def estimate_step(name, variant, batch, cfg, device) -> int:
    """``--dry-run``'s estimate (``lfx.memory``, on the meta device) of what ``train_fn`` holds above the steady
    state, for the device the suite runs on: the column to check against ``max_memory_allocated``."""
    model = build(name, variant, cfg["views"], torch.device("cpu"))
    est = estimate_training_memory(
        model, (batch, cfg["views"], 3, *cfg["size"]),
        lambda out, y: F.cross_entropy(out.logits.float(), y) + out.reg_loss,
        device="cuda" if device.type == "cuda" else "cpu",
        optimizer=lambda m: build_optimizer(m, lr=1e-5, weight_decay=0.01, fused=False))
    return est.step


def device_kernels(fn, device) -> int | None:
    """Device kernel events (``torch.profiler``) of one ``fn()``; None on the CPU."""
    if device.type != "cuda":
        return None
    fn()
    acts = [torch.profiler.ProfilerActivity.CPU, torch.profiler.ProfilerActivity.CUDA]
    with torch.profiler.profile(activities=acts) as prof:
        fn()
        torch.cuda.synchronize(device)
    return sum(e.device_type == torch.autograd.DeviceType.CUDA for e in prof.events())


def ops_unit(variant, cfg, device) -> dict:
    from bench_dispatch import count_ops  # the lead's operator counter (aten operators that are not views)

    x, target = batch_of(cfg, 1, device)
    row = {"variant": variant, "ops": {}, "kernels": {}}
    for name in ("lfx", "cmnext"):
        model = build(name, variant, cfg["views"], device)

        def fwd_bwd(model=model):
            model.train()
            out = model(x)
            (F.cross_entropy(out.logits, target) + out.reg_loss).backward()
        fns = {"forward": forward_fn(model, x, None), "fwd+bwd": fwd_bwd}
        row["ops"][name] = {mode: count_ops(fn) for mode, fn in fns.items()}
        row["kernels"][name] = {mode: device_kernels(fn, device) for mode, fn in fns.items()}
    return row


def memory_ratio(peaks: dict, name: str = "lfx") -> str:
    """``name``/CMNeXt peak memory; n/a under 1 MiB (the CPU's resident set moves by pages and reuses freed memory)."""
    return f"{peaks[name] / peaks['cmnext']:.3f}" if peaks["cmnext"] >= 2**20 else "n/a"


def ms(t: dict) -> str:
    return f"{t['median'] * 1e3:.2f}"


def section_table(name: str, rows: list[dict]) -> str:
    if name == "block":
        return markdown_table(
            ["stage C x H x W", "GEMMs fwd ms", "block fwd ms", "block/GEMMs fwd", "GEMMs fwd+bwd ms",
             "block fwd+bwd ms", "block/GEMMs fwd+bwd"],
            [[r["shape"], ms(r["forward"]["gemms"]), ms(r["forward"]["fopasm"]), f"{r['forward_ratio']:.2f}x",
              ms(r["train"]["gemms"]), ms(r["train"]["fopasm"]), f"{r['train_ratio']:.2f}x"] for r in rows])
    if name == "ops":
        out = []
        for r in rows:
            for what in ("ops", "kernels"):
                for mode in ("forward", "fwd+bwd"):
                    cm, lfx = r[what]["cmnext"][mode], r[what]["lfx"][mode]
                    ratio = f"x{lfx / cm:.2f}" if cm else "n/a"
                    out.append([r["variant"].upper(), what, mode, cm, lfx, ratio])
        return markdown_table(["variant", "count", "pass", "CMNeXt", "LFX", "LFX/CMNeXt"], out)
    header = ["variant", "batch", "CMNeXt fwd ms", "LFX fwd ms", "LFX/CMNeXt fwd", "CMNeXt step ms",
              "LFX step ms", "LFX/CMNeXt step"]
    compiled = name.startswith("compiled")
    header += ["compile s (CMNeXt / LFX)", "max |logits - eager| (CMNeXt / LFX)"] if compiled else \
        ["CMNeXt step MiB", "LFX step MiB", "LFX/CMNeXt step memory", "LFX/CMNeXt fwd memory",
         "LFX --checkpoint-blocks/CMNeXt step", "its step memory", "--dry-run estimate of the step MiB (CMNeXt / LFX / LFX --checkpoint-blocks)"]
    out = []
    for r in rows:
        row = [r["variant"].upper(), r["batch"], ms(r["forward"]["cmnext"]), ms(r["forward"]["lfx"]),
               f"{r['forward_ratio']:.3f}", ms(r["train"]["cmnext"]), ms(r["train"]["lfx"]), f"{r['train_ratio']:.3f}"]
        if compiled:
            row += [f"{r['compile_s']['cmnext']:.0f} / {r['compile_s']['lfx']:.0f}",
                    f"{r['max_abs_diff_vs_eager']['cmnext']:.1e} / {r['max_abs_diff_vs_eager']['lfx']:.1e}"]
        else:
            mem, est = r["memory"], r.get("estimate")
            row += [f"{mem['train']['cmnext'] / 2**20:.0f}", f"{mem['train']['lfx'] / 2**20:.0f}",
                    memory_ratio(mem["train"]), memory_ratio(mem["forward"]), *checkpointed_cells(r),
                    " / ".join(f"{est[n] / 2**20:.0f}" for n in ("cmnext", "lfx", "lfx-ckpt")) if est else ""]
        out.append(row)
    return markdown_table(header, out)


def markdown(data: dict) -> str:
    cfg = data["config"]
    lines = [f"# FoP-ASM on {data['device_name']}", "",
             f"{cfg['size'][0]}x{cfg['size'][1]} input, {cfg['views']} views, {CLASSES} classes; medians of "
             f"{cfg['repeats']} alternating runs after {cfg['warmup']} warm-up runs; ratios are medians of the "
             f"per-round ratios (LFX/CMNeXt, block/GEMMs). Memory: peak `max_memory_allocated` above the "
             f"memory in use before the run (on the CPU, resident-set growth: rough). Compile backend "
             f"`{cfg['backend']}`. Budget {data['budget_s']:.0f} s, used {data['elapsed_s']:.0f} s"
             + (" (smoke run)." if data["smoke"] else ".")]
    for name in SECTIONS:
        sec = data["sections"][name]
        lines += ["", f"## {name} ({sec['status']})", "", sec["about"]]
        if sec["rows"]:
            lines += ["", section_table(name, sec["rows"])]
        lines += [f"- skipped {s['unit']}: {s['reason']}" for s in sec["skipped"]]
        lines += [f"- FAILED {s['unit']}: {s['error']}" for s in sec["failed"]]
    lines += ["", f"Machine: `{data['machine']}`"]
    return "\n".join(lines)


ABOUT = {
    "block": "FoP-ASM block vs its five 1x1-projection GEMMs (bench_block.GemmFloor), batch 1, 4 auxiliary views, fp32.",
    "models_fp32": "LFX vs CMNeXt, fp32 eager: forward (eval, no grad), training step (fwd, bwd, AdamW), peak memory.",
    "ops": "aten operators that are not views (bench_dispatch.count_ops) and device kernels (torch.profiler's "
           "CUDA events: kernels, memcpy and memset), "
           "fp32 eager, batch 1; fwd+bwd is forward, loss and backward without the optimizer.",
    "models_bf16": "As models_fp32 under bf16 autocast.",
    "models_fp16": "As models_fp32 under fp16 autocast, training with a GradScaler.",
    "compiled_fp32": "torch.compile'd models, fp32, batch 1; compile s = first forward + first training step.",
    "compiled_bf16": "torch.compile'd models under bf16 autocast, batch 1.",
}


def units(cfg) -> list[tuple[str, str, object]]:
    """(section, unit name, thunk(device)) in running order."""
    todo = [("block", f"{c}x{h}x{w}", partial(block_unit, (c, h, w), cfg)) for c, h, w in cfg["stages"]]
    eager = [(f"models_{d}", f"{v} batch {b}", partial(models_unit, v, b, DTYPES[d], cfg))
             for d in ("fp32",) for v in cfg["variants"] for b in cfg["batches"]]
    todo += eager + [("ops", v, partial(ops_unit, v, cfg)) for v in cfg["variants"]]
    todo += [(f"models_{d}", f"{v} batch {b}", partial(models_unit, v, b, DTYPES[d], cfg))
             for d in ("bf16", "fp16") for v in cfg["variants"] for b in cfg["batches"]]
    todo += [(f"compiled_{d}", f"{v} batch 1", partial(models_unit, v, 1, DTYPES[d], cfg, compiled=True))
             for d in ("fp32", "bf16") for v in cfg["variants"]]
    return todo


def summary(rows: list[dict]) -> str:
    """The unit's ratios in one line (LFX/CMNeXt, or block/GEMMs); empty when it failed."""
    if not rows:
        return ""
    r, who = rows[0], "block/GEMMs" if "shape" in rows[0] else "LFX/CMNeXt"
    if "ops" in r:
        return "; LFX/CMNeXt " + ", ".join(f"{what} {mode} x{r[what]['lfx'][mode] / r[what]['cmnext'][mode]:.2f}"
                                          for what in ("ops", "kernels") for mode in ("forward", "fwd+bwd")
                                          if r[what]["cmnext"][mode])
    return f"; {who} forward {r['forward_ratio']:.3f}, training step {r['train_ratio']:.3f}"


def sanitized(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


#: Rough relative cost of a section's units, to share them out among ``--jobs`` processes.
WEIGHT = {"block": 0.1, "ops": 0.2, "models": 1.0, "compiled": 5.0}


def share_out(sections: list[str], todo: list, jobs: int) -> list[list[str]]:
    """``sections`` in at most ``jobs`` groups of about equal weight (heaviest first, each to the lightest)."""
    cost = {s: sum(WEIGHT[s.split("_")[0]] for sec, _, _ in todo if sec == s) for s in sections}
    groups: list[list[str]] = [[] for _ in range(min(jobs, len(sections)))]
    for s in sorted(sections, key=lambda s: -cost[s]):
        min(groups, key=lambda g: sum(cost[x] for x in g)).append(s)
    return [sorted(g, key=SECTIONS.index) for g in groups if g]


def run_units(todo: list, data: dict, budget: Budget, name: str, device: torch.device) -> Path:
    """Each unit in turn (or skipped, over budget), the results written after every one."""
    path = write_results(name, markdown(data), data)
    for section, unit, thunk in todo:
        sec = data["sections"][section]
        kind = section.split("_")[0]  # the estimate: the last unit's time of the same kind (models_*: one kind)
        if not budget.fits(kind):
            need = f"~{budget.last.get(kind, 0):.0f} s needed of {budget.seconds:.0f}"
            sec["skipped"].append({"unit": unit, "reason": f"over budget: {budget.elapsed():.0f} s used, {need}"})
        else:
            t0 = time.perf_counter()
            try:
                sec["rows"].append(thunk(device))
            except Exception as err:  # recorded, and the run goes on: one failure loses no other section
                traceback.print_exc()
                sec["failed"].append({"unit": unit, "error": f"{type(err).__name__}: {err}"})
            took = time.perf_counter() - t0
            budget.took(kind, took)
            print(f"{section} {unit}: {took:.1f} s{summary(sec['rows'][-1:])}", flush=True)
        if len(sec["rows"]) + len(sec["skipped"]) + len(sec["failed"]) == sum(s == section for s, _, _ in todo):
            sec["status"] = "failed" if sec["failed"] else "done" if not sec["skipped"] else \
                ("partial" if sec["rows"] else "skipped")
        data["elapsed_s"] = budget.elapsed()
        path = write_results(name, markdown(data), data)
    return path


def run_jobs(groups: list[list[str]], args, data: dict, name: str, budget: Budget) -> Path:
    """The smoke run's section groups in parallel child processes (``--jobs``), merged into one result."""
    with tempfile.TemporaryDirectory(prefix="gpu_suite_jobs_") as tmp:
        children = []
        for k, group in enumerate(groups):
            out = Path(tmp) / str(k)
            out.mkdir()
            cmd = [sys.executable, str(Path(__file__).resolve()), "--smoke", "--jobs", "1", "--child",
                   "--device", args.device, "--budget-s", str(args.budget_s), "--threads", str(args.threads),
                   "--out", str(out), "--sections", *group]
            with open(out / "stderr.txt", "w") as err:  # a file, not a pipe: a chatty child never blocks
                children.append((group, out, subprocess.Popen(cmd, stderr=err)))
        for group, out, proc in children:
            proc.wait()
            err = (out / "stderr.txt").read_text()
            sys.stderr.write(err)
            result = out / f"{name}.json"
            if result.exists():
                done = json.loads(result.read_text())["sections"]
                for s in group:
                    data["sections"][s] = done[s]
            else:  # the child died before writing anything: its sections say how
                for s in group:
                    data["sections"][s].update(status="failed", failed=[
                        {"unit": "all", "error": f"job exited {proc.returncode}: {err.strip()[-500:]}"}])
    data["elapsed_s"] = budget.elapsed()
    return write_results(name, markdown(data), data)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--budget-s", type=float, default=450.0, help="seconds for the whole run (default 450)")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, MiT-B0, compile backend eager (for CI on the CPU)")
    parser.add_argument("--out", type=Path, help="results folder (default benchmarks/results; a temporary one with --smoke)")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    parser.add_argument("--sections", nargs="+", choices=SECTIONS, default=SECTIONS, metavar="SECTION",
                        help=f"run only these sections (default all: {' '.join(SECTIONS)}); the others are "
                             "written as not selected")
    parser.add_argument("--jobs", type=int, help="with --smoke: processes that share out the sections "
                                                 "(default 2); timed runs always take one")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)  # one of --jobs' processes
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: CUDA is not available here (use --device cpu, or --smoke)")
    jobs = args.jobs if args.jobs is not None else (2 if args.smoke else 1)
    if jobs < 1 or (jobs > 1 and not args.smoke):
        parser.error(f"--jobs {jobs}: runs side by side disturb each other's timings, so more than one job "
                     "is for --smoke only, and at least one is needed")
    torch.set_num_threads(args.threads)
    cfg = SMOKE if args.smoke else FULL
    _common.RESULTS = args.out or (Path(tempfile.mkdtemp(prefix="gpu_suite_")) if args.smoke else _common.RESULTS)
    device_name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    name = f"gpu_{sanitized(device_name)}"
    budget = Budget(args.budget_s, cfg["guess_s"])
    selected = [s for s in SECTIONS if s in args.sections]
    data = {"device_name": device_name, "smoke": args.smoke, "budget_s": args.budget_s, "elapsed_s": 0.0,
            "config": {k: v for k, v in cfg.items() if k != "guess_s"}, "machine": machine(args.threads),
            "sections": {s: {"status": "pending" if s in selected else "not selected", "about": ABOUT[s],
                             "rows": [], "skipped": [], "failed": []} for s in SECTIONS}}
    todo = [u for u in units(cfg) if u[0] in selected]
    groups = share_out(selected, todo, jobs)
    path = run_jobs(groups, args, data, name, budget) if len(groups) > 1 else \
        run_units(todo, data, budget, name, device)
    if not args.child:
        print(path)
    if any(sec["failed"] for sec in data["sections"].values()):
        raise SystemExit("some units failed: see FAILED in " + str(path))


if __name__ == "__main__":
    main()
