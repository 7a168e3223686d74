"""Wrap a four-stage backbone with FoP-ASM blocks (LFX, Sec. III-D) and a cross-view fusion.

The backbone runs its own forward; a forward hook on each stage replaces the stage's output, so the
backbone's code, modules and state_dict keys stay as they were and its checkpoints keep loading. At
stage ``k`` the hook reads the center view X_1 and the auxiliary views X_2..X_S, applies FoP-ASM
(X^_s = X_s + gamma * r~_s), fuses the auxiliary views into the center (:mod:`fopasm.fusion`) and hands
the result back to the backbone in its own layout:

- ``aux_path="shared"``: the views are folded into the batch, ``'b s c h w -> (b s) c h w'``, and every
  view runs through every stage.
- ``aux_path="downsample"``: the paper's scheme. The center runs through whole stages; the auxiliary
  views only through each stage's downsampling layer (stem or patch embedding for stage 0).

The hooks act only inside :meth:`LightFieldBackbone.forward`; the backbone called on its own is the
plain backbone. :meth:`LightFieldBackbone.unwrap` removes them.
"""

from __future__ import annotations

import inspect
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import torch
from torch import Tensor, nn
from torch.nn.modules.batchnorm import _BatchNorm

from ._errors import FoPASMError
from ._layouts import first_tensor, from_nchw, replace_first, to_nchw
from .block import FoPASM
from .discovery import STRIDES, StageInfo, find_stages
from .fusion import ViewFusion

__all__ = ["LightFieldBackbone", "WrapOutput", "wrap"]

AUX_PATHS = ("shared", "downsample")
FUSIONS = ("light", "full", "none")
_BLOCK_OPTIONS = tuple(p for p in inspect.signature(FoPASM.__init__).parameters if p not in ("self", "channels"))
_WRAPPED: weakref.WeakSet[nn.Module] = weakref.WeakSet()  # backbones that carry our hooks


class WrapOutput(NamedTuple):
    """What a wrapped backbone returns (a NamedTuple, so it traces)."""

    center: list[Tensor]  #: four (b, c_k, h_k, w_k) maps at strides 4, 8, 16, 32: the fused center
    aux: list[Tensor]  #: four (b, s-1, c_k, h_k, w_k) maps: the modulated auxiliary views
    reg_loss: Tensor | None  #: 0-dim, the stages' lambda * L_reg summed (None for ``need_loss=False``)


@dataclass
class _Run:
    """State of one forward call, shared by the four stage hooks."""

    b: int
    s: int
    size: tuple[int, int]
    need_loss: bool = True
    aux_in: Tensor | None = None  # downsample path: ((b a), c, h, w) auxiliary input of the next chain
    chain_args: dict[int, tuple[tuple, dict]] = field(default_factory=dict)  # center's extra args per chain module
    center: list[Tensor] = field(default_factory=list)
    aux: list[Tensor] = field(default_factory=list)
    reg: list[Tensor] = field(default_factory=list)


class LightFieldBackbone(nn.Module):
    """A backbone with FoP-ASM blocks and a cross-view fusion after its four stages.

    Build it with :func:`wrap`. The backbone is ``self.backbone`` (its keys unchanged), every adapter
    parameter is under ``self.adapters`` (``blocks.<k>`` and ``fusion.<k>``).

    Shapes:
        views ``(b, s, 3, h, w)`` (or a list of ``s`` tensors ``(b, 3, h, w)``), view 0 the center, to a
        :class:`WrapOutput`.
    """

    def __init__(
        self,
        backbone: nn.Module,
        stages: list[StageInfo],
        blocks: dict[int, FoPASM],
        fusions: list[nn.Module] | None,
        *,
        num_views: int,
        aux_path: str,
        in_chans: int,
        fixed_views: bool,
        config: dict,
    ) -> None:
        super().__init__()
        self.backbone = backbone
        self.stages = stages
        self.num_views, self.aux_path, self.in_chans, self.fixed_views = num_views, aux_path, in_chans, fixed_views
        self.config = config  # what save_adapter stores beside the weights
        self.adapters = nn.Module()
        self.adapters.blocks = nn.ModuleDict({str(k): b for k, b in blocks.items()})
        if fusions is not None:
            self.adapters.fusion = nn.ModuleList(fusions)
        modules = dict(backbone.named_modules())
        # held in a plain tuple so they are not registered twice (their parameters belong to the backbone)
        self._chains = tuple(tuple(modules[n] for n in (s.downsample or ())) for s in stages)
        self._runs: list[_Run] = []
        self._freeze_norms = False
        self._handles = [modules[s.name].register_forward_hook(partial(self._stage_hook, k))
                         for k, s in enumerate(stages)]
        if aux_path == "downsample":  # modules such as Swin's patch merging take more than the map
            self._handles += [m.register_forward_pre_hook(self._chain_args_hook, with_kwargs=True)
                              for chain in self._chains for m in chain]
        self._active = True  # a bool, not the handles: Dynamo cannot represent a RemovableHandle
        _WRAPPED.add(backbone)

    # -- forward ---------------------------------------------------------------------------------------
    def _check_views(self, views: Tensor | Sequence[Tensor]) -> Tensor:
        if isinstance(views, (list, tuple)):
            if not views or not all(isinstance(v, Tensor) and v.dim() == 4 for v in views):
                raise FoPASMError("views given as a list must hold s tensors of shape (b, 3, h, w), got "
                                  f"{[tuple(v.shape) if isinstance(v, Tensor) else type(v).__name__ for v in views]}")
            if any(v.shape != views[0].shape for v in views):
                raise FoPASMError(f"all views must have one shape, got {[tuple(v.shape) for v in views]}")
            views = torch.stack(list(views), dim=1)
        if not isinstance(views, Tensor):
            raise TypeError(f"views must be a tensor (b, s, 3, h, w) or a list of (b, 3, h, w), got {type(views)}")
        if views.dim() != 5:
            raise FoPASMError(f"views must be (b, s, {self.in_chans}, h, w) with view 0 the center, got shape "
                              f"{tuple(views.shape)}; for one sample use views.unsqueeze(0)")
        if not views.is_floating_point():
            raise TypeError(f"views must be floating point, got {views.dtype}")
        _, s, c, h, w = views.shape
        if self.fixed_views and s != self.num_views:
            raise FoPASMError(f"this wrap serves num_views={self.num_views} (its fusion module is fixed), got "
                              f"{s} views in views of shape {tuple(views.shape)}")
        if s < 2:
            raise FoPASMError(f"views must hold the center and at least one auxiliary view (s >= 2), got s={s}")
        if c != self.in_chans:
            raise FoPASMError(f"the backbone takes {self.in_chans}-channel images, got {c} channels in views of "
                              f"shape {tuple(views.shape)}")
        need = self.stages[-1].stride
        if h < need or w < need:
            raise FoPASMError(f"views of {h}x{w} are too small for the four strides: need at least {need}x{need} "
                              f"(stride {need})")
        return views

    def forward(self, views: Tensor | Sequence[Tensor], *, need_loss: bool = True) -> WrapOutput:
        """Run the views through the backbone with the adapters.

        Args:
            views: ``(b, s, c, h, w)`` or a list of ``s`` tensors ``(b, c, h, w)``; view 0 is the center.
            need_loss: False for inference: ``reg_loss`` is None and the blocks skip computing it.

        Returns:
            :class:`WrapOutput` with ``.center`` (four NCHW maps), ``.aux`` and ``.reg_loss``.

        Raises:
            FoPASMError: a view count the wrap cannot serve, the wrong channel count, too small an input.
            TypeError: not a tensor or not floating point.
        """
        if not self._active:
            raise FoPASMError("this wrapper was unwrapped; wrap the backbone again with fopasm.wrap")
        views = self._check_views(views)
        b, s = views.shape[:2]
        run = _Run(b, s, (views.shape[-2], views.shape[-1]), need_loss)
        self._runs.append(run)
        try:
            if self.aux_path == "shared":
                self.backbone(views.flatten(0, 1))
            else:
                run.aux_in = views[:, 1:].flatten(0, 1)  # the image: NCHW
                self.backbone(views[:, 0])
        finally:
            self._runs.pop()
        if len(run.center) != len(self.stages):
            raise FoPASMError(f"only {len(run.center)} of the stages {[st.name for st in self.stages]} ran in the "
                              "backbone's forward; pass stages= with modules its forward calls")
        if not need_loss:
            reg = None
        else:
            reg = torch.stack(run.reg).sum() if run.reg else views.new_zeros((), dtype=torch.float32)
        return WrapOutput(run.center, run.aux, reg)

    def _chain_args_hook(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        if self._runs:  # the arguments besides the map (e.g. (height, width)) hold for the aux views too
            self._runs[-1].chain_args[id(module)] = (args[1:], kwargs)

    def _run_chain(self, k: int, run: _Run) -> Tensor:
        info = self.stages[k]
        a = from_nchw(run.aux_in, info.downsample_input_layout or "NCHW")
        for m in self._chains[k]:
            extra, kwargs = run.chain_args.get(id(m), ((), {}))
            a = first_tensor(m(a, *extra, **kwargs))
        return to_nchw(a, info.downsample_layout, run.size, info.stride).unflatten(0, (run.b, run.s - 1))

    def _stage_hook(self, k: int, module: nn.Module, args: tuple, output: object) -> object:
        if not self._runs:
            return None  # the backbone called on its own: leave the output alone
        run, info = self._runs[-1], self.stages[k]
        x = to_nchw(first_tensor(output), info.layout, run.size, info.stride)
        if self.aux_path == "shared":
            x = x.unflatten(0, (run.b, run.s))
            center, aux = x[:, 0], x[:, 1:]
        else:
            center, aux = x, self._run_chain(k, run)
        if str(k) in self.adapters.blocks:
            out = self.adapters.blocks[str(k)](center, aux, need_loss=run.need_loss)
            center, aux = out.center, out.aux
            if run.need_loss:
                run.reg.append(out.reg_loss)
        if hasattr(self.adapters, "fusion"):
            center = self.adapters.fusion[k](center, aux)
        run.center.append(center)
        run.aux.append(aux)
        if self.aux_path == "shared":
            return replace_first(output, from_nchw(torch.cat([center.unsqueeze(1), aux], dim=1).flatten(0, 1),
                                                   info.layout))
        run.aux_in = aux.flatten(0, 1)
        return replace_first(output, from_nchw(center, info.layout))

    # -- training mode, unwrap -------------------------------------------------------------------------
    def train(self, mode: bool = True) -> LightFieldBackbone:
        """Set the mode; BatchNorm layers of a frozen backbone stay in eval mode (their statistics frozen)."""
        super().train(mode)
        if self._freeze_norms:
            for m in self.backbone.modules():
                if isinstance(m, _BatchNorm):
                    m.eval()
        return self

    def unwrap(self) -> nn.Module:
        """Remove the hooks and return the backbone, untouched; this wrapper cannot run afterwards."""
        for h in self._handles:
            h.remove()
        self._handles, self._active = [], False
        _WRAPPED.discard(self.backbone)
        return self.backbone

    @property
    def channels(self) -> list[int]:
        """Channels of the four stages."""
        return [s.channels for s in self.stages]

    @property
    def strides(self) -> list[int]:
        """Strides of the four stages."""
        return [s.stride for s in self.stages]

    def extra_repr(self) -> str:
        return (f"stages={[s.name for s in self.stages]}, channels={self.channels}, num_views={self.num_views}, "
                f"aux_path={self.aux_path!r}, fusion={self.config['fusion']!r}")


def _build_fusions(fusion: object, channels: list[int], factory: dict) -> tuple[list[nn.Module] | None, bool]:
    """The fusion modules per stage and whether they fix the view count (user modules may)."""
    if isinstance(fusion, str):
        if fusion not in FUSIONS:
            raise FoPASMError(f"fusion must be one of {FUSIONS}, four modules or a callable channels -> module; "
                              f"got fusion={fusion!r}")
        if fusion == "none":
            return None, False
        mixing = "channel" if fusion == "light" else "full"
        return [ViewFusion(c, mixing=mixing, **factory) for c in channels], False
    if isinstance(fusion, (list, tuple, nn.ModuleList)):
        mods = list(fusion)
        if len(mods) != 4 or not all(isinstance(m, nn.Module) for m in mods):
            raise FoPASMError(f"fusion as a sequence must hold four nn.Modules, one per stage; got {fusion!r}")
        return mods, True
    if callable(fusion) and not isinstance(fusion, nn.Module):
        mods = [fusion(c) for c in channels]
        if not all(isinstance(m, nn.Module) for m in mods):
            raise FoPASMError("fusion as a callable must return an nn.Module for each stage's channels")
        return mods, True
    raise FoPASMError(f"fusion must be one of {FUSIONS}, four modules or a callable channels -> module; "
                      f"got {type(fusion).__name__}")


def wrap(
    backbone: nn.Module,
    *,
    num_views: int,
    stages: Sequence[str] | str = "auto",
    aux_path: str = "shared",
    fusion: str | Sequence[nn.Module] | Callable[[int], nn.Module] = "light",
    at_stages: Sequence[int] = (0, 1, 2, 3),
    layout: str | Sequence[str] | None = None,
    input_size: tuple[int, int] | None = None,
    **block_options: object,
) -> LightFieldBackbone:
    """Wrap ``backbone`` so it takes light-field views and returns FoP-ASM-modulated stage features.

    Everything is found, checked and built before the backbone is touched; a failed wrap leaves it as
    it was. A fresh wrap (gamma = 0, zero fusion) computes the backbone's own stage features.

    Args:
        backbone: a four-stage image backbone (timm, torchvision, MiT-like) taking ``(b, 3, h, w)``.
        num_views: ``s``, the views per sample including the center (>= 2).
        stages: ``"auto"`` or four module names (see :func:`fopasm.discovery.find_stages`).
        aux_path: ``"shared"`` (all views through every stage) or ``"downsample"`` (aux views only through
            each stage's downsampling layer, the paper's scheme).
        fusion: ``"light"`` (per-channel :class:`~fopasm.fusion.ViewFusion`), ``"full"`` (1x1 conv
            ViewFusion), ``"none"`` (the center stream is left to you: fuse ``.aux`` yourself), four modules
            or a callable ``channels -> module``; a module maps ``center (b, c, h, w), aux (b, a, c, h, w)``
            to ``(b, c, h, w)``.
        at_stages: the stages (0..3) that carry a FoP-ASM block (the stage-wise ablation).
        layout: the stages' layout when discovery cannot tell (``"NCHW"``, ``"NHWC"``, ``"NLC"``).
        input_size: ``(h, w)`` of the probe image used by discovery.
        **block_options: passed to every :class:`~fopasm.FoPASM` (``embed_dim``, ``rank``, ``tau``, ...).

    Returns:
        A :class:`LightFieldBackbone`.

    Raises:
        FoPASMError: bad options, stages not found, or ``aux_path="downsample"`` on a backbone without
            separable downsampling layers.
        TypeError: ``backbone`` is not an ``nn.Module``.

    Example:
        >>> import timm
        >>> model = wrap(timm.create_model("resnet18", features_only=True), num_views=3)
        >>> out = model(torch.randn(1, 3, 3, 64, 64))
        >>> [tuple(f.shape) for f in out.center]
        [(1, 64, 16, 16), (1, 128, 8, 8), (1, 256, 4, 4), (1, 512, 2, 2)]
    """
    if not isinstance(backbone, nn.Module):
        raise TypeError(f"backbone must be an nn.Module, got {type(backbone).__name__}")
    if backbone in _WRAPPED:
        raise FoPASMError("this backbone is already wrapped; call .unwrap() on its wrapper first")
    if not isinstance(num_views, int) or isinstance(num_views, bool) or num_views < 2:
        raise FoPASMError(f"num_views must be an int >= 2 (the center and at least one auxiliary view), "
                          f"got num_views={num_views!r}")
    if aux_path not in AUX_PATHS:
        raise FoPASMError(f"aux_path must be one of {AUX_PATHS}, got aux_path={aux_path!r}")
    at = sorted(set(at_stages))
    if any(k not in (0, 1, 2, 3) for k in at) or len(at) != len(list(at_stages)):
        raise FoPASMError(f"at_stages must be distinct stage indices in 0..3, got at_stages={tuple(at_stages)!r}")
    unknown = sorted(set(block_options) - set(_BLOCK_OPTIONS))
    if unknown:
        raise FoPASMError(f"unknown option(s) {unknown}; FoP-ASM block options are {list(_BLOCK_OPTIONS)}")

    infos = find_stages(backbone, stages, layout=layout, input_size=input_size)
    if [i.stride for i in infos] != list(STRIDES):
        raise FoPASMError(f"stages {[i.name for i in infos]} have strides {[i.stride for i in infos]}, expected "
                          f"{list(STRIDES)}; pass stages= with the four stage ends at those strides")
    if aux_path == "downsample":
        missing = [i.name for i in infos if i.downsample is None]
        if missing:
            raise FoPASMError(
                f"aux_path='downsample' needs a separable downsampling layer before every stage; none found for "
                f"stages {missing} (it exists in timm PVTv2/MiT, ConvNeXt, Swin and MetaFormer, torchvision ConvNeXt "
                "and Swin, transformers SegFormer, ConvNeXt and Swin). Use aux_path='shared' for this backbone.")

    param = next(iter(backbone.parameters()), None)
    factory = {"device": block_options.pop("device", None) or (param.device if param is not None else None),
               "dtype": block_options.pop("dtype", None) or (param.dtype if param is not None else None)}
    blocks = {k: FoPASM(infos[k].channels, **block_options, **factory) for k in at}
    fusions, fixed = _build_fusions(fusion, [i.channels for i in infos], factory)
    in_chans = next((m.in_channels for m in backbone.modules() if isinstance(m, nn.Conv2d)), 3)
    options = {k: (v.__name__ if isinstance(v, type) else v) for k, v in block_options.items()}
    config = {
        "stages": [i.name for i in infos], "channels": [i.channels for i in infos], "strides": [i.stride for i in infos],
        "num_views": num_views, "aux_path": aux_path, "at_stages": at, "block_options": options,
        "fusion": fusion if isinstance(fusion, str) else "custom",
    }
    return LightFieldBackbone(backbone, infos, blocks, fusions, num_views=num_views, aux_path=aux_path,
                              in_chans=in_chans, fixed_views=fixed, config=config)
