"""fopasm.wrap on transformers backbones (SegFormer, ConvNeXt, Swin, AutoBackbone) and timm MetaFormer.

Tiny configs with random weights, no hub (HF_HUB_OFFLINE=1), 64x64 inputs. Written against the module
names of the installed transformers (5.x: ``stages.k``; 4.x: ``encoder.layer_norm.k``); discovery finds
either, so the tests name no module.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from collections import OrderedDict, namedtuple  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402
import transformers  # noqa: E402
from timm.layers import GroupNorm1  # noqa: E402
from timm.models.metaformer import Attention, LayerNorm2dNoBias, LayerNormNoBias, MetaFormer, SepConv  # noqa: E402
from torch import nn  # noqa: E402

from fopasm import FoPASMError, wrap  # noqa: E402
from fopasm._layouts import first_tensor, replace_first  # noqa: E402

torch.set_num_threads(1)
SIZE = (64, 64)
FOUR = ["stage1", "stage2", "stage3", "stage4"]


def _hidden(model: nn.Module, x: torch.Tensor, **kw) -> list[torch.Tensor]:
    """The model's own four stage maps, NCHW, from its ``hidden_states`` (the first entry is the stem's)."""
    out = model(x, output_hidden_states=True, **kw)
    # Swin: the maps are reshaped_hidden_states (hidden_states are tokens in transformers 4.x)
    return list(getattr(out, "reshaped_hidden_states", None) or out.hidden_states)[-4:]


def segformer() -> nn.Module:
    return transformers.SegformerModel(transformers.SegformerConfig(
        hidden_sizes=[8, 16, 24, 32], depths=[1, 2, 1, 1], num_attention_heads=[1, 1, 2, 2], decoder_hidden_size=16))


def convnext(backbone: bool = False) -> nn.Module:
    cfg = transformers.ConvNextConfig(hidden_sizes=[8, 16, 24, 32], depths=[1, 1, 2, 1], out_features=FOUR)
    return transformers.ConvNextBackbone(cfg) if backbone else transformers.ConvNextModel(cfg)


def swin(backbone: bool = False) -> nn.Module:
    cfg = transformers.SwinConfig(image_size=64, embed_dim=8, depths=[1, 2, 1, 1], num_heads=[1, 1, 2, 2],
                                  window_size=2, out_features=FOUR)
    return transformers.SwinBackbone(cfg) if backbone else transformers.SwinModel(cfg)


def resnet_backbone() -> nn.Module:
    return transformers.ResNetBackbone(transformers.ResNetConfig(
        embedding_size=8, hidden_sizes=[8, 16, 24, 32], depths=[1, 1, 1, 1], out_features=FOUR))


def metaformer(kind: str) -> nn.Module:
    """poolformer_s12 / convformer_s18 / caformer_s18 with their token mixers and norms, at a tiny width."""
    options = {
        "poolformer": dict(downsample_norm=None, mlp_act=nn.GELU, mlp_bias=True, norm_layers=GroupNorm1,
                           layer_scale_init_values=1e-5, res_scale_init_values=None, use_mlp_head=False),
        "convformer": dict(token_mixers=SepConv, norm_layers=LayerNorm2dNoBias),
        "caformer": dict(token_mixers=[SepConv, SepConv, Attention, Attention],
                         norm_layers=[LayerNorm2dNoBias] * 2 + [LayerNormNoBias] * 2),
    }[kind]
    return MetaFormer(depths=(1, 1, 1, 1), dims=(16, 32, 64, 96), num_classes=0, **options)


# id: (builder, reference features of the plain backbone on (b, 3, h, w), aux paths)
BACKBONES = {
    "hf-segformer": (segformer, _hidden, ("shared", "downsample")),
    "hf-convnext": (convnext, _hidden, ("shared", "downsample")),
    "hf-swin": (swin, lambda m, x: _hidden(m, x, output_hidden_states_before_downsampling=True),
                ("shared", "downsample")),
    "hf-convnext-backbone": (lambda: convnext(True), _hidden, ("shared", "downsample")),
    "hf-swin-backbone": (lambda: swin(True), _hidden, ("shared", "downsample")),
    "hf-resnet-backbone": (resnet_backbone, _hidden, ("shared",)),
    "timm-poolformer": (lambda: metaformer("poolformer"), None, ("shared", "downsample")),
    "timm-convformer": (lambda: metaformer("convformer"), None, ("shared", "downsample")),
    "timm-caformer": (lambda: metaformer("caformer"), None, ("shared", "downsample")),
}
CASES = [(name, path) for name, (_, _, paths) in BACKBONES.items() for path in paths]


def metaformer_stages(model: nn.Module, x: torch.Tensor) -> list[torch.Tensor]:
    maps, x = [], model.stem(x)
    for stage in model.stages:
        x = stage(x)
        maps.append(x)
    return maps


def views(b: int = 2, s: int = 3, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, s, 3, *SIZE, generator=torch.Generator().manual_seed(seed))


def perturb(model) -> None:
    gen = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for p in model.adapters.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=gen))


def reference(name: str, backbone: nn.Module, x: torch.Tensor) -> list[torch.Tensor]:
    own = BACKBONES[name][1]
    return own(backbone, x) if own is not None else metaformer_stages(backbone, x)


@pytest.mark.parametrize(("name", "aux_path"), CASES)
def test_fresh_wrap_is_the_backbone(name: str, aux_path: str) -> None:
    backbone = BACKBONES[name][0]().eval()
    keys = list(backbone.state_dict())
    model = wrap(backbone, num_views=3, aux_path=aux_path)
    assert list(backbone.state_dict()) == keys
    x = views()
    with torch.no_grad():
        out = model(x)
        center = reference(name, backbone, x[:, 0])
        aux = [f.unflatten(0, (2, 2)) for f in reference(name, backbone, x[:, 1:].flatten(0, 1))]
    assert [tuple(f.shape) for f in out.center] == [tuple(f.shape) for f in center]
    assert [f.shape[-1] for f in out.center] == [SIZE[1] // s for s in (4, 8, 16, 32)]
    if aux_path == "downsample":  # the center runs alone: bit for bit the backbone's own features
        assert all(torch.equal(a, b) for a, b in zip(out.center, center))
    else:  # views folded into the batch: equal to float rounding, and the aux views are the backbone's too
        for a, b in zip(out.center + out.aux, center + aux):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(("name", "aux_path"), CASES)
def test_aux_views_reach_center(name: str, aux_path: str) -> None:
    model = wrap(BACKBONES[name][0](), num_views=3, aux_path=aux_path, drop=0.0).eval()
    perturb(model)  # gamma and the fusion non-zero
    x = views()
    x2 = x.clone()
    x2[:, 1:] = torch.rand(x2[:, 1:].shape, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        a, b = model(x), model(x2)
    assert all(not torch.allclose(u, v) for u, v in zip(a.center, b.center))
    out = model(x)
    (sum(f.mean() for f in out.center) + out.reg_loss).backward()
    assert all(model.adapters.blocks[str(k)].subspace.gamma.grad.abs() > 0 for k in range(4))


def test_resnet_backbone_has_no_downsample_path() -> None:
    backbone = resnet_backbone()
    with pytest.raises(FoPASMError, match="separable downsampling layer.*encoder.stages.1"):
        wrap(backbone, num_views=3, aux_path="downsample")
    assert all(not m._forward_hooks and not m._forward_pre_hooks for m in backbone.modules())


def test_unwrap_removes_chain_hooks() -> None:
    backbone = swin().eval()
    x = views()[:, 0]
    with torch.no_grad():
        before = backbone(x).last_hidden_state
    model = wrap(backbone, num_views=3, aux_path="downsample")
    perturb(model)
    model(views())
    model.unwrap()
    assert all(not m._forward_hooks and not m._forward_pre_hooks for m in backbone.modules())
    with torch.no_grad():
        assert torch.equal(backbone(x).last_hidden_state, before)


def test_outputs_are_written_back_in_their_structure() -> None:
    t, u = torch.zeros(1), torch.ones(1)
    assert first_tensor((t, 3, 4)) is t and replace_first((t, 3, 4), u) == (u, 3, 4)
    assert replace_first([t, 2], u) == [u, 2]
    pair = namedtuple("pair", "x y")
    out = replace_first(pair(t, 5), u)
    assert isinstance(out, pair) and out.x is u and out.y == 5
    mo = transformers.modeling_outputs.BaseModelOutput(last_hidden_state=t, hidden_states=(t,))
    new = replace_first(mo, u)
    assert type(new) is type(mo) and new.last_hidden_state is u and new.hidden_states == (t,)
    assert first_tensor(OrderedDict(a=t)) is t and first_tensor((3, t)) is None and first_tensor(()) is None
    with pytest.raises(FoPASMError, match="int"):
        replace_first(3, u)
