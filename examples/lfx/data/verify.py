"""``python -m lfx.data verify <root>``: check a downloaded UrbanLF or DUTLF-V2 root (counts per split,
sizes, label values, missing views); exit status 1 if anything is wrong."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from fopasm.lightfield import view_set

from .common import ANGULAR, IGNORE_INDEX, DatasetError, read_gray, read_rgb
from .dutlf import dutlf_dirs, dutlf_names, read_focal_stack, read_mosaic
from .urbanlf import read_urbanlf_label, urbanlf_label_file, urbanlf_samples

__all__ = ["main", "verify"]


def _verify_urbanlf(root: Path, num_classes: int, limit: int | None, problems: list[str]) -> None:
    print(f"UrbanLF at {root} (label ids 1..{num_classes} valid, 0/255 unlabelled)")
    all_views = view_set("lf80", ANGULAR)
    for split in ("train", "val", "test"):
        if not (root / split).is_dir():
            print(f"  {split}: missing")
            continue
        try:
            samples = urbanlf_samples(root, split)
        except (DatasetError, FileNotFoundError) as err:
            problems.append(str(err))
            continue
        sizes, kinds, ids, unlabelled = set(), {"real": 0, "syn": 0}, set(), 0
        for folder in samples[:limit]:
            missing = [
                f"{u + 1}_{v + 1}.png"
                for u, v in all_views
                if not (folder / f"{u + 1}_{v + 1}.png").is_file()
            ]
            if missing:
                problems.append(f"{folder}: missing {len(missing)} of 81 views: {', '.join(missing[:6])}")
            try:
                label = urbanlf_label_file(folder)
                shapes = {tuple(read_rgb(folder / f"{u + 1}_{v + 1}.png").shape[1:])
                          for u, v in all_views if (folder / f"{u + 1}_{v + 1}.png").is_file()}  # fmt: skip
                if len(shapes) > 1:
                    problems.append(f"{folder}: views of different sizes {sorted(shapes)}")
                sizes |= shapes
                if label is None:
                    unlabelled += 1
                    if split != "test":
                        problems.append(f"{folder}: no label.npy or 5_5_label.npy")
                    continue
                kinds["real" if label.name == "label.npy" else "syn"] += 1
                lab = read_urbanlf_label(label, num_classes, shapes.pop() if len(shapes) == 1 else None)
                ids |= {int(i) + 1 for i in lab.unique() if i != IGNORE_INDEX}
            except (DatasetError, FileNotFoundError) as err:
                problems.append(str(err))
        counted = f" (checked {min(limit, len(samples))})" if limit else ""
        size_txt = ", ".join(f"{h}x{w}" for h, w in sorted(sizes)) or "-"
        print(
            f"  {split}: {len(samples)} samples{counted}, views {size_txt}, labels: {kinds['real']} real (label.npy), "
            f"{kinds['syn']} syn (5_5_label.npy), {unlabelled} none; label ids present {sorted(ids)}"
        )


def _verify_dutlf(root: Path, limit: int | None, problems: list[str]) -> None:
    print(f"DUTLF-V2 at {root}")
    for split in ("train", "test"):
        dirs = dutlf_dirs(root, split)
        if not dirs["images"].parent.is_dir():
            print(f"  {split}: missing ({dirs['images'].parent})")
            continue
        absent = [str(d) for d in dirs.values() if not d.is_dir()]
        problems += [f"{d}: folder missing" for d in absent]
        try:
            names = dutlf_names(root, split)
        except (DatasetError, FileNotFoundError) as err:
            problems.append(str(err))
            continue
        sizes, mask_values, ok = set(), set(), {"focals": 0, "array": 0}
        for name in names[:limit]:
            try:
                hw = tuple(read_rgb(dirs["images"] / f"{name}.jpg").shape[1:])
                sizes.add(hw)
                mask = read_gray(dirs["masks"] / f"{name}.png")
                mask_values |= set(np.unique(mask).tolist())
                if mask.shape != hw:
                    problems.append(f"{dirs['masks'] / name}.png: mask is {mask.shape}, the image is {hw}")
            except (DatasetError, FileNotFoundError) as err:
                problems.append(str(err))
                continue
            for part in ("focals", "array"):
                path = dirs[part] / f"{name}{'.mat' if part == 'focals' else '.jpg'}"
                try:
                    tile = read_focal_stack(path, hw) if part == "focals" else read_mosaic(path, [(4, 4)])
                    if part == "array" and tuple(tile.shape[-2:]) != hw:
                        problems.append(
                            f"{path}: mosaic tiles are {tuple(tile.shape[-2:])}, the image is {hw}"
                        )
                    ok[part] += 1
                except (DatasetError, FileNotFoundError) as err:
                    problems.append(str(err))
        binary = mask_values <= {0, 255}
        print(
            f"  {split}: {len(names)} samples, images {', '.join(f'{h}x{w}' for h, w in sorted(sizes)) or '-'}, "
            f"{ok['focals']} focal stacks and {ok['array']} mosaics readable, mask values "
            f"{'0/255' if binary else f'{len(mask_values)} distinct (binarised at > 128)'}"
        )


def verify(
    root: str | Path, dataset: str | None = None, *, num_classes: int = 14, limit: int | None = None
) -> list[str]:
    """Check a dataset root, print counts per split, sizes, label values; return the problems found.

    Args:
        root: a UrbanLF root (with ``train/``, ``val/``, ``test/``) or a DUTLF-V2 root (``Train/``, ``Test/``).
        dataset: ``"urbanlf"`` or ``"dutlf"``; ``None`` guesses from the folders.
        num_classes: valid UrbanLF label ids are ``1..num_classes``.
        limit: check only the first ``limit`` samples of each split.
    """
    root = Path(root)
    if not root.is_dir():
        return [f"{root}: no such folder"]
    if dataset is None:
        if (root / "Train").is_dir() or (root / "Test").is_dir():
            dataset = "dutlf"
        elif any((root / s).is_dir() for s in ("train", "val", "test")):
            dataset = "urbanlf"
        else:
            return [
                f"{root}: neither a UrbanLF root (train/, val/, test/) nor a DUTLF-V2 root (Train/, Test/)"
            ]
    problems: list[str] = []
    if dataset == "urbanlf":
        _verify_urbanlf(root, num_classes, limit, problems)
    elif dataset == "dutlf":
        _verify_dutlf(root, limit, problems)
    else:
        return [f"dataset must be 'urbanlf' or 'dutlf', got {dataset!r}"]
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lfx.data", description="Check a UrbanLF or DUTLF-V2 root."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("verify", help="count samples, check files, sizes and label values")
    p.add_argument("root")
    p.add_argument("--dataset", choices=["urbanlf", "dutlf"], default=None)
    p.add_argument("--num-classes", type=int, default=14)
    p.add_argument("--limit", type=int, default=None, help="check only the first N samples per split")
    args = parser.parse_args(argv)
    problems = verify(args.root, args.dataset, num_classes=args.num_classes, limit=args.limit)
    if problems:
        print(f"{len(problems)} problem(s):")
        for line in problems:
            print(f"  - {line}")
        return 1
    print("OK")
    return 0
