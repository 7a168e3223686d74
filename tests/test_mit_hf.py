"""lfx.mit.load_mit_checkpoint on MiT weights in transformers' names: save_pretrained folders, hub-style files,
sharded folders and 5.x state dicts, checked by reproducing a random SegformerModel's four hidden states."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import safetensors.torch as st  # noqa: E402
import torch  # noqa: E402
import transformers  # noqa: E402
from lfx.mit import build_mit, load_mit_checkpoint, mit_stage  # noqa: E402
from torch import nn  # noqa: E402

from fopasm import FoPASMError  # noqa: E402

torch.set_num_threads(1)


def mit_b0_segformer() -> nn.Module:
    """SegformerModel with MiT-B0's config (the transformers defaults), random weights, MiT's LayerNorm eps.

    transformers builds every SegFormer LayerNorm with eps 1e-5; MiT (and the camera branch) uses 1e-6 in
    the blocks' norms and the stage norms: set those here so the two compute the same function.
    """
    torch.manual_seed(0)
    model = transformers.SegformerModel(transformers.SegformerConfig()).eval()
    for name, m in model.named_modules():
        if isinstance(m, nn.LayerNorm) and not any(p in name for p in ("patch_embeddings", "attention")):
            m.eps = 1e-6
    return model


def camera_features(mit: nn.Module, x: torch.Tensor) -> list[torch.Tensor]:
    maps = []
    for k in range(4):
        x = mit_stage(mit, k, x)
        maps.append(x)
    return maps


def assert_reproduces(mit: nn.Module, model: nn.Module) -> None:
    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = model(x, output_hidden_states=True).hidden_states
        got = camera_features(mit.eval(), x)
    assert len(ref) == 4
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_save_pretrained_folder_reproduces_hidden_states(tmp_path: Path) -> None:
    model = mit_b0_segformer()
    model.save_pretrained(tmp_path / "mit")
    mit = build_mit("b0")
    before = camera_features(mit.eval(), torch.rand(1, 3, 64, 64))
    report = load_mit_checkpoint(mit, tmp_path / "mit", strict=True)
    assert report.missing == report.unexpected == report.mismatched == []
    assert len(report.loaded) == len(st.load_file(str(tmp_path / "mit" / "model.safetensors")))
    assert_reproduces(mit, model)
    assert not torch.allclose(before[0], camera_features(mit, torch.rand(1, 3, 64, 64))[0])


def test_hub_style_files_sharded_folders_and_5x_state_dicts(tmp_path: Path) -> None:
    model = mit_b0_segformer()
    model.save_pretrained(tmp_path / "plain")
    state = st.load_file(str(tmp_path / "plain" / "model.safetensors"))
    # the hub's nvidia/mit-b* checkpoints: SegformerForImageClassification, keys segformer.encoder.* + classifier
    hub = {f"segformer.{k}": v for k, v in state.items()} | {"classifier.weight": torch.zeros(10, 256)}
    torch.save(hub, tmp_path / "pytorch_model.bin")
    mit = build_mit("b0")
    report = load_mit_checkpoint(mit, tmp_path / "pytorch_model.bin")
    assert report.unexpected == ["classifier.weight"] and report.missing == []
    assert_reproduces(mit, model)
    # a sharded save_pretrained folder
    model.save_pretrained(tmp_path / "sharded", max_shard_size="500KB")
    assert (tmp_path / "sharded" / "model.safetensors.index.json").is_file()
    mit = build_mit("b0")
    load_mit_checkpoint(mit, tmp_path / "sharded", strict=True)
    assert_reproduces(mit, model)
    # the module's own state_dict (5.x names when transformers 5 is installed), with a segformer. prefix
    mit = build_mit("b0")
    load_mit_checkpoint(mit, {f"segformer.{k}": v for k, v in model.state_dict().items()}, strict=True)
    assert_reproduces(mit, model)


def test_bad_transformers_checkpoints_are_named(tmp_path: Path) -> None:
    mit = build_mit("b0")
    own = {k: v.clone() for k, v in mit.state_dict().items()}
    sd = {"encoder.block.0.0.attention.self.key.weight": torch.zeros(32, 32),  # value linear missing
          "encoder.patch_embeddings.0.proj.weight": torch.zeros(16, 3, 7, 7)}  # wrong width
    report = load_mit_checkpoint(mit, sd)
    assert report.unexpected == ["encoder.block.0.0.attention.self.key.weight"]
    assert report.mismatched == [("encoder.patch_embeddings.0.proj.weight", (16, 3, 7, 7), (32, 3, 7, 7))]
    with pytest.raises(FoPASMError, match="strict=True"):
        load_mit_checkpoint(mit, sd, strict=True)
    assert all(torch.equal(v, mit.state_dict()[k]) for k, v in own.items())
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty.*model.safetensors"):
        load_mit_checkpoint(mit, tmp_path / "empty")
    st.save_file({"encoder.layer_norm.0.weight": torch.ones(7)}, str(tmp_path / "w.safetensors"))
    with pytest.raises(FoPASMError, match="w.safetensors.*1 shape-mismatched"):
        load_mit_checkpoint(mit, tmp_path / "w.safetensors", strict=True)
