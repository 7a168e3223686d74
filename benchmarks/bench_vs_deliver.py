"""The rebuilt CMNeXt-B2 and LFX-B2 against DELIVER's released CMNeXt (the paper's own code), side by side.

    python benchmarks/bench_vs_deliver.py --deliver PATH [--repeats 5] [--warmup 1] [--device cpu]

PATH is a checkout of github.com/jamycheung/DELIVER (its ``semseg`` package is imported from there; nothing
of it lives in this repository). Its imports that CMNeXt does not use (tabulate, fvcore, mmcv) get small
stand-ins when they are not installed; the one used, ``mmcv.cnn.build_norm_layer``, is stood in for
BatchNorm2d only, which is what CMNeXt asks of it (``norm_cfg=dict(type="BN")``).

Builds DELIVER's ``CMNeXt("CMNeXt-B2", 14, ["img", + 4 auxiliary names])``, copies its weights into the
rebuild with the released semantics (``bug_compat=True, camera_norm_eps=1e-5``, the training scripts'
``--released-cmnext``) and with the fixed default, and reports the largest logit difference of each
against DELIVER. Then times forward (eval, no grad) and the training step (forward, backward, AdamW) of
DELIVER, the rebuilt CMNeXt (both semantics) and LFX-B2 (default), in alternation, batch 1, medians of
``--repeats`` rounds; the per-round ratios pair each run with DELIVER's in the same round.
Writes results/vs_deliver.{md,json}. Without ``--deliver`` it says so and exits 0.
"""

from __future__ import annotations

import argparse
import importlib.machinery
import re
import statistics
import sys
import time
import types
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from _common import machine, markdown_table, sync, write_results  # noqa: E402

NUM_CLASSES = 14
AUX_NAMES = ["depth", "event", "lidar", "extra"]  # DELIVER only counts them
# seconds of one run of one model at 480x640 on one thread of this project's CPU machine
RUN_S = {"forward": 3.5, "train": 9.5}
STAND_INS: list[str] = []  # the modules import_deliver stood in for


def _stand_ins() -> list[str]:
    """Stand in for the modules DELIVER imports but CMNeXt does not need, where not installed; their names."""

    def unused(name):
        def fail(*args, **kwargs):
            raise RuntimeError(f"{name} is a stand-in of bench_vs_deliver.py; install the real package")
        return fail

    def build_norm_layer(cfg, num_features):  # mmcv's, for the BN config CMNeXt's PPX blocks use
        if cfg.get("type") != "BN":
            raise RuntimeError(f"the mmcv stand-in builds BatchNorm2d only, got {cfg}")
        layer = torch.nn.BatchNorm2d(num_features)
        for p in layer.parameters():
            p.requires_grad = cfg.get("requires_grad", True)
        return "bn", layer

    fakes = {
        "tabulate": {"tabulate": lambda rows, *args, **kwargs: str(rows)},  # torch._dynamo prints with it too
        "fvcore": {},
        "fvcore.nn": {"flop_count_table": unused("fvcore"), "FlopCountAnalysis": unused("fvcore")},
        "mmcv": {}, "mmcv.cnn": {"build_norm_layer": build_norm_layer, "ConvModule": unused("mmcv")},
    }
    used = []
    for name, attrs in fakes.items():
        try:
            __import__(name)
        except ImportError:
            used.append(name)
            sys.modules[name] = types.ModuleType(name)
            sys.modules[name].__spec__ = importlib.machinery.ModuleSpec(name, None)
            sys.modules[name].__dict__.update(attrs)
            parent, _, child = name.rpartition(".")
            if parent:  # `from fvcore.nn import ...` needs fvcore.nn as an attribute too
                setattr(sys.modules[parent], child, sys.modules[name])
    return used


def import_deliver(path: Path):
    """DELIVER's ``semseg.models.CMNeXt`` from the checkout at ``path``."""
    if not (path / "semseg" / "models" / "cmnext.py").is_file():
        raise SystemExit(f"--deliver {path}: no semseg/models/cmnext.py there; point it at a DELIVER "
                         "checkout")
    import timm  # noqa: F401  (imported before the stand-ins, so it and torch._dynamo see the real modules)

    STAND_INS.extend(_stand_ins())
    sys.path.insert(0, str(path))
    from semseg.models import CMNeXt

    return CMNeXt


# DELIVER's names -> the rebuild's; the camera branch goes through official_to_timm_key (SegFormer's names).
_PPX_LOCAL = {"attn.conv0.": "attn.dw.", "attn.conv4.": "attn.proj.", "mlp.dwconv.dwconv.": "mlp.dw.",
              "c_nets.0.": "eca."}
_RULES = [
    (r"extra_downsample_layers\.(\d)\.proj\.module\.", lambda m: f"aux_embed.{m[1]}.proj."),
    (r"extra_block(\d)\.(\d+)\.(attn\.conv[04]\.|mlp\.dwconv\.dwconv\.|c_nets\.0\.)?",
     lambda m: f"ppx.{int(m[1]) - 1}.{m[2]}.{_PPX_LOCAL.get(m[3], '')}"),
    (r"extra_norm(\d)\.", lambda m: f"aux_norm.{int(m[1]) - 1}."),
    (r"FRMs\.(\d)\.(channel|spatial)_weights\.mlp\.", lambda m: f"frm.{m[1]}.{m[2]}_mlp."),
    (r"FFMs\.(\d)\.cross\.(?:cross_attn\.)?(channel_proj|kv|end_proj|norm)([12])\.",
     lambda m: f"ffm.{m[1]}.cross.{m[2]}.{int(m[3]) - 1}."),
    (r"FFMs\.(\d)\.channel_emb\.(channel_embed\.)?",
     lambda m: f"ffm.{m[1]}.channel_embed.{'main.' if m[2] else ''}"),
    (r"decode_head\.linear_c(\d)\.proj\.", lambda m: f"head.proj.{int(m[1]) - 1}."),
    (r"decode_head\.linear_fuse\.conv\.", lambda m: "head.fuse.0."),
    (r"decode_head\.linear_fuse\.bn\.", lambda m: "head.fuse.1."),
    (r"decode_head\.linear_pred\.", lambda m: "head.classifier."),
]
_PER_VIEW = [  # per-view layers, stacked along a leading view axis in the rebuild
    (r"extra_downsample_layers\.(\d)\.norm\.ln_(\d)\.(weight|bias)",
     lambda m: f"aux_embed.{m[1]}.norm.{m[3]}"),
    (r"extra_score_predictor\.(\d)\.score_nets\.(\d)\.([01])\.(weight|bias)",
     lambda m: f"hub.{m[1]}.{('dw', 'score')[int(m[3])]}_{m[4]}"),
]


def deliver_to_rebuild(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """DELIVER's CMNeXt state dict in the rebuild's names."""
    from lfx.mit import official_to_timm_key

    out: dict[str, torch.Tensor] = {}
    stacked: dict[str, dict[int, torch.Tensor]] = {}
    for key, value in state.items():
        rest = key.removeprefix("backbone.")
        if view := next(((m, name) for p, name in _PER_VIEW if (m := re.fullmatch(p, rest))), None):
            stacked.setdefault(view[1](view[0]), {})[int(view[0][2])] = value
        elif rule := next(((m, repl) for p, repl in _RULES if (m := re.match(p, rest))), None):
            out[rule[1](rule[0]) + rest[rule[0].end():]] = value
        elif (camera := official_to_timm_key(rest)) is not None:
            out["camera." + camera] = value
        else:
            raise KeyError(f"no rebuild name for DELIVER's {key}")
    for name, views in stacked.items():
        out[name] = torch.stack([views[i] for i in sorted(views)])
    return out


def build_models(deliver_cls, views: int, device: torch.device) -> dict[str, torch.nn.Module]:
    from lfx.models import build_lfx

    torch.manual_seed(0)
    deliver = deliver_cls("CMNeXt-B2", NUM_CLASSES, ["img", *AUX_NAMES[: views - 1]])
    state = deliver_to_rebuild(deliver.state_dict())
    models = {"deliver": deliver}
    for name, kwargs in (("cmnext_released", dict(bug_compat=True, camera_norm_eps=1e-5)), ("cmnext", {})):
        model = build_lfx("seg", "b2", num_views=views, num_classes=NUM_CLASSES, fopasm=False, **kwargs)
        model.load_state_dict(state, strict=True)
        models[name] = model
    lfx = build_lfx("seg", "b2", num_views=views, num_classes=NUM_CLASSES)
    missing, unexpected = lfx.load_state_dict(state, strict=False)
    if unexpected or any(not k.startswith("fopasm.") for k in missing):
        raise RuntimeError(f"LFX did not take DELIVER's weights: missing {missing[:3]}, "
                           f"unexpected {unexpected[:3]}")
    models["lfx"] = lfx
    return {n: m.to(device) for n, m in models.items()}


def logits(name: str, model: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The model's logits for views ``x (b, S, 3, H, W)``: DELIVER takes a list of per-view maps."""
    if name == "deliver":
        return model(list(x.unbind(1)))
    return model(x).logits


def forward_fn(name, model, x):
    def run():
        model.eval()
        with torch.no_grad():
            logits(name, model, x)
    return run


def train_step_fn(name, model, x, target):
    opt = torch.optim.AdamW(model.parameters(), lr=1e-5)

    def step():
        model.train()
        if name == "deliver":
            loss = F.cross_entropy(logits(name, model, x), target, ignore_index=255)
        else:
            out = model(x)
            loss = F.cross_entropy(out.logits, target, ignore_index=255) + out.reg_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return step


def time_rounds(fns: dict, *, repeats: int, warmup: int, device: torch.device) -> dict[str, dict]:
    """Wall-clock and this thread's CPU time of each candidate, in rounds whose order rotates.

    The CPU time (``time.thread_time``; one thread runs the ops on CPU) leaves out the time other processes
    hold the core, so on a shared machine it is the steadier of the two; on CUDA only wall-clock counts.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times = {name: {"all": [], "cpu_all": []} for name in fns}
    names = list(fns)
    for r in range(repeats):
        for name in names[r % len(names):] + names[:r % len(names)]:
            sync(device)
            t0, c0 = time.perf_counter(), time.thread_time()
            fns[name]()
            sync(device)
            times[name]["all"].append(time.perf_counter() - t0)
            times[name]["cpu_all"].append(time.thread_time() - c0)
    for t in times.values():
        t["median"], t["cpu_median"] = statistics.median(t["all"]), statistics.median(t["cpu_all"])
    return times


def paired(times: dict, name: str, key: str = "all") -> dict:
    """Median and range of the per-round ratios name / deliver (runs of one round, so drift cancels)."""
    r = sorted(a / b for a, b in zip(times[name][key], times["deliver"][key]))
    return {"median": statistics.median(r), "min": r[0], "max": r[-1]}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--deliver", type=Path, help="a DELIVER checkout (github.com/jamycheung/DELIVER)")
    parser.add_argument("--repeats", type=int, default=5, help="alternating rounds per mode (default 5)")
    parser.add_argument("--warmup", type=int, default=1,
                        help="warm-up runs of each model per mode (default 1)")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    parser.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    parser.add_argument("--views", type=int, default=5, help="views with the center (default 5)")
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    parser.add_argument("--no-train", action="store_true", help="skip the training-step timing")
    parser.add_argument("--name", default="vs_deliver", help="results/<name>.{md,json} (default vs_deliver)")
    parser.add_argument("--note", default="", help="what else was running, written into the results")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.warmup < 0 or args.threads < 1:
        parser.error(f"--repeats and --threads must be >= 1 and --warmup >= 0, got {args.repeats}, "
                     f"{args.threads}, {args.warmup}")
    if not 2 <= args.views <= 1 + len(AUX_NAMES):
        parser.error(f"--views must be 2..{1 + len(AUX_NAMES)}, got {args.views}")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is available here")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.deliver is None:
        print("bench_vs_deliver: skipped, no --deliver PATH given "
              "(a checkout of github.com/jamycheung/DELIVER)")
        return
    deliver_cls = import_deliver(args.deliver.resolve())
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    per_round = 4 * (RUN_S["forward"] + (0 if args.no_train else RUN_S["train"]))
    pixels = args.size[0] * args.size[1] / (480 * 640)
    minutes = (args.repeats + args.warmup) * per_round * pixels / 60 + 0.5  # + building the models
    print(f"expected run time (one CPU thread): ~{minutes:.0f} min", flush=True)
    models = build_models(deliver_cls, args.views, device)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, args.views, 3, *args.size, generator=g).to(device)
    target = torch.randint(0, NUM_CLASSES, (1, *args.size), generator=g).to(device)

    with torch.no_grad():
        ref = logits("deliver", models["deliver"].eval(), x)
        diffs = {n: float((logits(n, models[n].eval(), x) - ref).abs().max())
                 for n in ("cmnext_released", "cmnext")}
    print(f"max |logits - DELIVER's|: {diffs} (logits up to {float(ref.abs().max()):.3g})", flush=True)

    t0 = time.perf_counter()
    fwd = time_rounds({n: forward_fn(n, m, x) for n, m in models.items()}, repeats=args.repeats,
                      warmup=args.warmup, device=device)
    print("forward medians (s):", {n: round(v["median"], 3) for n, v in fwd.items()}, flush=True)
    train = None
    if not args.no_train:
        train = time_rounds({n: train_step_fn(n, m, x, target) for n, m in models.items()},
                            repeats=args.repeats, warmup=args.warmup, device=device)
        print("training-step medians (s):", {n: round(v["median"], 3) for n, v in train.items()}, flush=True)
    elapsed = time.perf_counter() - t0
    write_report(args, fwd, train, diffs, float(ref.abs().max()), elapsed)


LABELS = {"deliver": "DELIVER CMNeXt-B2", "cmnext_released": "rebuilt CMNeXt-B2, --released-cmnext",
          "cmnext": "rebuilt CMNeXt-B2, default", "lfx": "LFX-B2, default"}


def write_report(args, fwd, train, diffs, scale, elapsed) -> None:
    modes = {"forward": fwd, **({"training step": train} if train else {})}
    ratios = {mode: {n: paired(t, n) for n in t if n != "deliver"} for mode, t in modes.items()}
    cpu_ratios = {mode: {n: paired(t, n, "cpu_all") for n in t if n != "deliver"}
                  for mode, t in modes.items()}

    def ratio(r):
        return "1" if r is None else f"x{r['median']:.3f} (x{r['min']:.3f}-x{r['max']:.3f})"

    rows = []
    for mode, t in modes.items():
        for n in t:
            spread = f"{min(t[n]['all']):.3f}-{max(t[n]['all']):.3f}"
            rows.append([mode, LABELS[n], f"{t[n]['median']:.3f}", spread, ratio(ratios[mode].get(n)),
                         f"{t[n]['cpu_median']:.3f}", ratio(cpu_ratios[mode].get(n))])
    info = machine(args.threads)
    md = (f"# Rebuilt CMNeXt-B2 and LFX-B2 against DELIVER's released CMNeXt-B2\n\n"
          f"`python benchmarks/bench_vs_deliver.py --deliver PATH"
          f"{'' if args.repeats == 5 else f' --repeats {args.repeats}'}` ({elapsed / 60:.1f} min of timing). "
          f"{args.size[0]}x{args.size[1]}, {args.views} views, {NUM_CLASSES} classes, batch 1, "
          f"device {args.device}, {args.threads} thread(s), the same weights in all four (LFX's FoP-ASM "
          f"blocks at their identity init); "
          f"medians of {args.repeats} alternating rounds after {args.warmup} warm-up run(s); ratios are the "
          f"medians (and ranges) of the per-round ratios to DELIVER's run of the same round, for wall-clock "
          f"time and for this thread's CPU time (which leaves out the time other processes hold the core)."
          f"\n\n"
          f"Largest logit difference to DELIVER (logits up to {scale:.3g}): released semantics "
          f"{diffs['cmnext_released']:.3g}, fixed default {diffs['cmnext']:.3g} (the default differs by "
          f"design: the restore step without the reshape, MiT's LayerNorm eps).\n\n"
          + markdown_table(["mode", "model", "median (s)", "range (s)", "vs DELIVER", "CPU time (s)",
                            "CPU time vs DELIVER"], rows)
          + f"\n\nDELIVER from `{args.deliver}`; stand-ins for its unused imports: "
          f"{', '.join(STAND_INS) or 'none'}.\n\n"
          f"What else was running: {args.note or 'see other_heavy_processes below'}.\n\n"
          f"Machine: `{info}`\n")
    data = {"machine": info, "args": {k: str(v) for k, v in vars(args).items()}, "stand_ins": STAND_INS,
            "max_abs_diff": diffs, "forward": fwd, "train": train, "ratios": ratios,
            "cpu_time_ratios": cpu_ratios, "elapsed_s": elapsed}
    print(write_results(args.name, md, data))


if __name__ == "__main__":
    main()
