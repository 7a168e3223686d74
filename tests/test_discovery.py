"""Stage discovery against real timm and torchvision backbones (random weights)."""

from __future__ import annotations

import pytest
import timm
import torch
import torchvision.models as tvm
from torch import nn

from fopasm import FoPASMError
from fopasm.discovery import find_stages, read_layout

torch.set_num_threads(1)


def tiny_swin() -> nn.Module:
    # timm Swin accepts only its configured size; a non-square one exercises the fallback probe size
    return timm.create_model("swin_tiny_patch4_window7_224", img_size=(64, 96), window_size=2, embed_dim=16,
                             depths=(1, 1, 1, 1), num_heads=(1, 1, 1, 1))


# timm full models: compare with the model's own feature_info at strides 4..32
TIMM_FULL = ["resnet18", "convnext_atto", "pvt_v2_b0", "efficientnet_b0", "mobilenetv3_small_100", "regnetx_002"]

# torchvision: the stage layout as documented (style.md) and each family's channel widths
TORCHVISION = {
    "resnet18": (["layer1", "layer2", "layer3", "layer4"], [64, 128, 256, 512], "NCHW"),
    "resnext50_32x4d": (["layer1", "layer2", "layer3", "layer4"], [256, 512, 1024, 2048], "NCHW"),
    "convnext_tiny": (["features.1", "features.3", "features.5", "features.7"], [96, 192, 384, 768], "NCHW"),
    "swin_t": (["features.1", "features.3", "features.5", "features.7"], [96, 192, 384, 768], "NHWC"),
    "regnet_x_400mf": ([f"trunk_output.block{i}" for i in (1, 2, 3, 4)], [32, 64, 160, 400], "NCHW"),
    "efficientnet_b0": (["features.2", "features.3", "features.5", "features.8"], [24, 40, 112, 1280], "NCHW"),
    "mobilenet_v3_small": (["features.1", "features.3", "features.8", "features.12"], [16, 24, 48, 576], "NCHW"),
}


@pytest.mark.parametrize("name", TIMM_FULL)
def test_timm_full_models_match_feature_info(name: str) -> None:
    model = timm.create_model(name)
    expected = [f for f in model.feature_info if f["reduction"] in (4, 8, 16, 32)]
    stages = find_stages(model)
    assert [s.name for s in stages] == [f["module"] for f in expected]
    assert [s.channels for s in stages] == [f["num_chs"] for f in expected]
    assert [s.stride for s in stages] == [4, 8, 16, 32]
    assert {s.layout for s in stages} == {"NCHW"}


@pytest.mark.parametrize("name", ["resnet18", "convnext_atto", "efficientnet_b0"])
def test_timm_features_only_uses_the_last_four_levels(name: str) -> None:
    model = timm.create_model(name, features_only=True)
    info = model.feature_info
    stages = find_stages(model)
    # feature_info names 'stages.0', FeatureListNet's children are 'stages_0': return_layers has the real ones
    # (EfficientNetFeatures keeps the model's own names)
    real = list(getattr(model, "return_layers", None) or info.module_name())[-4:]
    assert [s.name for s in stages] == real
    assert [s.channels for s in stages] == info.channels()[-4:]
    assert [s.stride for s in stages] == info.reduction()[-4:] == [4, 8, 16, 32]


@pytest.mark.parametrize("name", list(TORCHVISION))
def test_torchvision_stage_layout(name: str) -> None:
    names, channels, layout = TORCHVISION[name]
    stages = find_stages(getattr(tvm, name)())
    assert [s.name for s in stages] == names
    assert [s.channels for s in stages] == channels
    assert [s.stride for s in stages] == [4, 8, 16, 32]
    assert {s.layout for s in stages} == {layout}


def test_timm_swin_is_nhwc_with_downsample_layers() -> None:
    model = tiny_swin()
    stages = find_stages(model)
    assert [s.name for s in stages] == [f["module"] for f in model.feature_info]
    assert [s.channels for s in stages] == [f["num_chs"] for f in model.feature_info]
    assert {s.layout for s in stages} == {"NHWC"}
    assert [s.downsample for s in stages] == [("patch_embed",)] + [(f"layers.{k}.downsample",) for k in (1, 2, 3)]


@pytest.mark.parametrize(
    ("model", "expected", "ds_layout"),
    [
        (lambda: timm.create_model("pvt_v2_b0"), [("patch_embed",)] + [(f"stages.{k}.downsample",) for k in (1, 2, 3)],
         "NHWC"),
        (lambda: timm.create_model("convnext_atto"), [("stem",)] + [(f"stages.{k}.downsample",) for k in (1, 2, 3)],
         "NCHW"),
        (tvm.convnext_tiny, [(f"features.{k}",) for k in (0, 2, 4, 6)], "NCHW"),
        (tvm.swin_t, [(f"features.{k}",) for k in (0, 2, 4, 6)], "NHWC"),
    ],
)
def test_downsampling_layers(model, expected, ds_layout) -> None:
    stages = find_stages(model())
    assert [s.downsample for s in stages] == expected
    assert {s.downsample_layout for s in stages} == {ds_layout}


def test_resnet_has_no_separable_downsampling() -> None:
    assert [s.downsample for s in find_stages(tvm.resnet18())] == [None] * 4


def test_probe_leaves_mode_and_statistics_alone() -> None:
    model = tvm.resnet18().train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    find_stages(model)
    assert model.training
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
    assert all(not m._forward_hooks for m in model.modules())


def test_explicit_stages_and_layout() -> None:
    model = tvm.swin_t()
    names = ["features.1", "features.3", "features.5", "features.7"]
    assert [s.channels for s in find_stages(model, names)] == [96, 192, 384, 768]
    # forcing NCHW on an NHWC map reads its last dim as width, not channels
    forced = find_stages(model, names, layout="NHWC")
    assert [s.layout for s in forced] == ["NHWC"] * 4


def test_unknown_stage_name_is_named() -> None:
    with pytest.raises(FoPASMError, match="layer9"):
        find_stages(tvm.resnet18(), ["layer1", "layer2", "layer3", "layer9"])
    with pytest.raises(FoPASMError, match="four module names"):
        find_stages(tvm.resnet18(), ["layer1"])
    with pytest.raises(FoPASMError, match="layout"):
        find_stages(tvm.resnet18(), layout="CHWN")


def test_failing_discovery_lists_candidates_and_the_fix() -> None:
    # only strides 2 and 4: no four stages
    model = nn.Sequential(nn.Conv2d(3, 8, 3, 2, 1), nn.ReLU(), nn.Conv2d(8, 16, 3, 2, 1), nn.Conv2d(16, 16, 1))
    with pytest.raises(FoPASMError) as info:
        find_stages(model)
    msg = str(info.value)
    assert "stride 2: 1 (8 ch, NCHW)" in msg and "stride 4: 3 (16 ch, NCHW)" in msg
    assert "stages=[" in msg


def test_read_layout_tokens_and_nhwc() -> None:
    assert read_layout((1, 12 * 8, 40), (96, 64)) == ("NLC", 8, 40)
    assert read_layout((1, 24, 16, 40), (96, 64)) == ("NHWC", 4, 40)
    assert read_layout((1, 40, 24, 16), (96, 64)) == ("NCHW", 4, 40)
    assert read_layout((1, 40, 7, 7), (96, 64)) is None
