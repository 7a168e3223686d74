"""LFX: CMNeXt with FoP-ASM between backbone encoding and cross-branch fusion (LFX paper, Sec. III; Fig. 1).

architecture.md Part B §3.5. Per stage k = 1..4, with the center view c and the auxiliary views a_m:

    c^      = MiT stage k (patch embedding, blocks, norm) of the previous camera map
    a^_m    = PatchEmbedParallel_k(a_m)                      shared conv + per-view LayerNorm
    c^, a^  = FoP-ASM_k(c^, a^)                              modulated center and views; adds L_reg^(k)
    a~, f   = SelfQueryHub_k(a^)                             re-weighted views, max-fused map
    f       = LN_k(PPX_k(f))
    c, f    = FRM_k(c^, f)                                   rectified; c is the camera's next input
    o_k     = FFM_k(c, f)                                    to the decoder
    a_m     = a~_m + f                                       restore step, the views' next input

and the logits are the MLP head over o_1..o_4, upsampled to the input size. ``fopasm=False`` is the
CMNeXt baseline; ``center_only=True`` is MiT + head on the center view alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from timm.layers import trunc_normal_
from torch import Tensor, nn

from fopasm import FoPASM, FoPASMError

from .cmnext import ChannelLayerNorm, PatchEmbedParallel, PerViewLayerNorm, PPXBlock, SelfQueryHub
from .fusion import FFM, FRM
from .head import MLPHead
from .mit import MIT_HEADS, build_mit, check_variant, load_mit_checkpoint, mit_stage
from .view_checks import check_views

__all__ = ["LFX", "LFXOutput", "build_lfx"]

PPX_MLP_RATIOS = (8, 8, 4, 4)
TASKS = ("seg", "sod")


class LFXOutput(NamedTuple):
    """What :meth:`LFX.forward` returns."""

    logits: Tensor  #: (b, num_classes, H, W) for "seg", (b, 1, H, W) for "sod", at the input size
    reg_loss: Tensor | None  #: 0-dim float32, the FoP-ASM subspace losses summed over stages (0 without FoP-ASM; None for need_loss=False)


class LFX(nn.Module):
    """LFX / CMNeXt / MiT-alone for light-field segmentation or salient object detection.

    Use :func:`build_lfx`; the arguments are the same.

    Views: ``forward`` takes ``(b, S, 3, H, W)``, view 0 the center. The model is built for
    ``num_views - 1`` auxiliary views; any ``1 <= S - 1 <= num_views - 1`` works at call time, and
    auxiliary view j always uses the per-view LayerNorms and hub scorer j (so fewer views drop the last
    ones' weights; under DDP that needs ``find_unused_parameters=True``). A model built with 2 views has no
    Self-Query Hub (CMNeXt skips it for one modality). ``center_only`` models read ``views[:, 0]`` only.
    """

    def __init__(
        self,
        variant: str = "b2",
        *,
        task: str = "seg",
        num_views: int = 5,
        num_classes: int = 14,
        fopasm: bool = True,
        fopasm_stages: Sequence[bool] = (True, True, True, True),
        frm: bool = True,
        ffm: bool = True,
        embed_dim: int | None = None,
        drop_path_rate: float = 0.1,
        center_only: bool = False,
        bug_compat: bool = False,
        camera_norm_eps: float | None = None,
        **fopasm_options: Any,
    ) -> None:
        super().__init__()
        row = check_variant(variant)
        if task not in TASKS:
            raise FoPASMError(f"task must be one of {TASKS}, got task={task!r}")
        if not isinstance(num_classes, int) or num_classes < 1:
            raise FoPASMError(f"num_classes must be a positive int, got num_classes={num_classes!r}")
        if not isinstance(num_views, int) or num_views < (1 if center_only else 2):
            raise FoPASMError(
                f"num_views counts the center too and must be >= 2 for a light-field model "
                f"(>= 1 with center_only=True), got num_views={num_views!r}"
            )
        stages = tuple(bool(s) for s in fopasm_stages)
        if len(stages) != 4:
            raise FoPASMError(
                f"fopasm_stages needs one flag per stage (4), got fopasm_stages={fopasm_stages!r}"
            )
        embed_dim = (256 if variant.lower() in ("b0", "b1") else 512) if embed_dim is None else embed_dim
        if fopasm_options:  # fail on a misspelt option before building anything, FoP-ASM on or off
            try:
                FoPASM(8, **fopasm_options)
            except TypeError as err:
                raise TypeError(f"unknown FoP-ASM option in {sorted(fopasm_options)}: {err}") from None

        self.variant, self.task, self.num_classes = variant.lower(), task, num_classes
        self.center_only, self.bug_compat = center_only, bug_compat
        self.num_aux_views = 0 if center_only else num_views - 1
        self.stage_channels = row.embed_dims
        self.use_frm, self.use_ffm = frm and not center_only, ffm and not center_only
        self.camera = build_mit(variant, drop_path_rate=drop_path_rate)
        if camera_norm_eps is not None and not camera_norm_eps > 0:
            raise FoPASMError(f"camera_norm_eps must be a positive number or None, got {camera_norm_eps!r}")
        if camera_norm_eps is not None:  # DELIVER's MiT: every LayerNorm at PyTorch's default 1e-5
            for mod in self.camera.modules():
                if isinstance(mod, nn.LayerNorm):
                    mod.eps = float(camera_norm_eps)
        dims, depths, m = row.embed_dims, row.depths, self.num_aux_views
        if not center_only:
            self.aux_embed = nn.ModuleList(
                [
                    PatchEmbedParallel(
                        3 if k == 0 else dims[k - 1],
                        dims[k],
                        m,
                        kernel_size=7 if k == 0 else 3,
                        stride=4 if k == 0 else 2,
                    )
                    for k in range(4)
                ]
            )
            self.hub = nn.ModuleList([SelfQueryHub(c, m) for c in dims]) if m > 1 else None
            # PPX blocks take the camera blocks' stochastic-depth rates, block by block.
            dpr = torch.linspace(0, drop_path_rate, sum(depths)).split(list(depths))
            self.ppx = nn.ModuleList(
                [
                    nn.Sequential(
                        *[PPXBlock(dims[k], mlp_ratio=PPX_MLP_RATIOS[k], drop_path=float(r)) for r in dpr[k]]
                    )
                    for k in range(4)
                ]
            )
            self.aux_norm = nn.ModuleList([ChannelLayerNorm(c) for c in dims])
            self.frm = nn.ModuleList([FRM(c) for c in dims]) if self.use_frm else None
            self.ffm = (
                nn.ModuleList([FFM(c, num_heads=h) for c, h in zip(dims, MIT_HEADS)])
                if self.use_ffm
                else None
            )
        self.head = MLPHead(dims, embed_dim, num_classes)
        self.init_weights()
        # FoP-ASM comes after the generic init: it keeps its own (gamma = 0, so it starts as the identity).
        self.fopasm = nn.ModuleDict(
            {
                str(k): FoPASM(dims[k], **fopasm_options)
                for k in range(4)
                if fopasm and stages[k] and not center_only
            }
        )
        self._markers: list[Tensor | None] | None = None

    def init_weights(self) -> None:
        """CMNeXt's init (§3.3): trunc-normal 0.02 Linear, fan-out normal Conv2d (k*k*out), norms 1/0.

        FoP-ASM blocks are left alone; modules with their own ``reset_parameters`` (the hub, the
        channel-first norms) keep theirs; PPX's Conv1d and layer scales keep PyTorch's/1e-2, as in CMNeXt.
        """
        skip = {id(mod) for blk in getattr(self, "fopasm", {}).values() for mod in blk.modules()}
        for mod in self.modules():
            if id(mod) in skip:
                continue
            if isinstance(mod, nn.Linear):
                trunc_normal_(mod.weight, std=0.02)
                if mod.bias is not None:
                    nn.init.zeros_(mod.bias)
            elif isinstance(mod, nn.Conv2d):
                fan_out = mod.kernel_size[0] * mod.kernel_size[1] * mod.out_channels
                nn.init.normal_(mod.weight, 0.0, math.sqrt(2.0 / fan_out))
                if mod.bias is not None:
                    nn.init.zeros_(mod.bias)
            elif isinstance(mod, (nn.LayerNorm, nn.BatchNorm2d)):
                nn.init.ones_(mod.weight)
                nn.init.zeros_(mod.bias)
            elif isinstance(mod, (ChannelLayerNorm, PerViewLayerNorm, SelfQueryHub)):
                mod.reset_parameters()

    def _restore(self, weighted: Tensor, fused: Tensor) -> Tensor:
        """Step 6 of §3.2: each view's next input is its hub-weighted map plus the rectified fused map."""
        if self.bug_compat:
            # The released code reshapes the NCHW maps as if they were tokens, scrambling their layout.
            b, a, c, h, w = weighted.shape
            weighted = weighted.contiguous().reshape(b, a, h, w, c).permute(0, 1, 4, 2, 3)
        return weighted + fused.unsqueeze(1)

    def forward(self, views: Tensor, *, need_loss: bool = True) -> LFXOutput:
        """Logits at the input size and the FoP-ASM regularization loss.

        Args:
            views: ``(b, S, 3, H, W)``, view 0 the center; ``1 <= S - 1 <= num_views - 1``
                (any ``S >= 1`` for ``center_only``). H and W need not be multiples of 32.
            need_loss: False for inference: ``reg_loss`` is None and the blocks skip computing it
                (the logits are the same).

        Returns:
            :class:`LFXOutput`: ``logits (b, num_classes, H, W)`` and ``reg_loss`` (0-dim, or None).

        Raises:
            FoPASMError: wrong rank, channel count, number of views or a too small input, or one value
                per channel at stage 4 while a BatchNorm there trains (:func:`lfx.view_checks.check_views`).
            TypeError: not a floating-point tensor.
        """
        check_views(self, views)
        out_size = views.shape[-2:]
        reg_loss = views.new_zeros((), dtype=torch.float32) if need_loss else None
        x_cam, aux = views[:, 0], views[:, 1:]
        features = []
        for k in range(4):
            center = mit_stage(self.camera, k, x_cam)
            if self.center_only:
                features.append(center)
                x_cam = center
                continue
            aux_k = self.aux_embed[k](aux)
            block = self.fopasm[str(k)] if str(k) in self.fopasm else None  # noqa: SIM401 (ModuleDict has no .get)
            if block is not None:
                if self._markers is not None and block.marker is not None:
                    self._markers[k] = block.marker.angular_marker(center, aux_k)
                # center and aux_k are this forward's own maps: the block may write its views into them
                center, aux_k, stage_loss = block(center, aux_k, need_loss=need_loss, inplace=True)
                if need_loss:
                    reg_loss = reg_loss + stage_loss
            if self.hub is not None:
                weighted, fused = self.hub[k](aux_k)
            else:
                weighted, fused = aux_k, aux_k[:, 0]
            fused = self.aux_norm[k](self.ppx[k](fused))
            if self.frm is not None:
                center, fused = self.frm[k](center, fused)
            # Without FFM the decoder gets the sum of the (rectified) camera and auxiliary maps.
            features.append(self.ffm[k](center, fused) if self.ffm is not None else center + fused)
            x_cam = center
            if k < 3:
                aux = self._restore(weighted, fused) if self.hub is not None else fused.unsqueeze(1)
        logits = F.interpolate(self.head(features), out_size, mode="bilinear", align_corners=False)
        return LFXOutput(logits, reg_loss)

    @torch.no_grad()
    def angular_markers(self, views: Tensor) -> list[Tensor | None]:
        """The FoP angular markers Phi of one forward pass, per stage (the paper's Fig. 2).

        Runs a forward pass under ``torch.no_grad`` in the model's current mode (call ``eval()`` first
        for a deterministic figure).

        Args:
            views: ``(b, S, 3, H, W)`` as for :meth:`forward`.

        Returns:
            Four entries: ``(b, S-1, 1 or 2, h_k, w_k)`` (2 channels for ``merge="cat"``), or None where the
            stage has no FoP-ASM block or its block has no marker (``marker=False``).
        """
        self._markers = [None] * 4
        try:
            self(views)
            return self._markers
        finally:
            self._markers = None

    def gammas(self) -> list[float | None]:
        """FoP-ASM's learnable gamma per stage (None where a stage has no block)."""
        return [
            float(self.fopasm[str(k)].gamma.detach()) if str(k) in self.fopasm else None for k in range(4)
        ]

    def extra_repr(self) -> str:
        stages = [str(k) in self.fopasm for k in range(4)]
        return (
            f"variant={self.variant!r}, task={self.task!r}, num_aux_views={self.num_aux_views}, "
            f"num_classes={self.num_classes}, center_only={self.center_only}, fopasm_stages={stages}, "
            f"frm={self.use_frm}, ffm={self.use_ffm}"
        )


def build_lfx(
    task: str = "seg",
    variant: str = "b2",
    num_views: int = 5,
    num_classes: int | None = None,
    fopasm: bool = True,
    fopasm_stages: Sequence[bool] = (True, True, True, True),
    frm: bool = True,
    ffm: bool = True,
    pretrained: str | None = None,
    embed_dim: int | None = None,
    drop_path_rate: float = 0.1,
    center_only: bool = False,
    bug_compat: bool = False,
    camera_norm_eps: float | None = None,
    **fopasm_options: Any,
) -> LFX:
    """Build LFX (``fopasm=True``), CMNeXt (``fopasm=False``) or MiT alone (``center_only=True``).

    Args:
        task: "seg" (semantic segmentation) or "sod" (salient object detection, one logit channel).
        variant: MiT size "b0".."b5".
        num_views: views per sample including the center (5 = center + 4 auxiliary).
        num_classes: segmentation classes (default 14, UrbanLF); "sod" always has 1 (None or 1 accepted).
        fopasm: FoP-ASM on the stages flagged in ``fopasm_stages``.
        fopasm_stages: per stage, whether it carries a FoP-ASM block (the stage-wise ablation).
        frm: the Feature Rectification Modules; off, camera and auxiliary maps pass through unchanged.
        ffm: the Feature Fusion Modules; off, the decoder gets ``c_k + f_k`` (camera + fused auxiliary map).
        pretrained: an official SegFormer ``mit_b*.pth`` loaded into the camera branch; the report is printed
            and kept as ``model.pretrained_report``.
        embed_dim: the decoder's ``E``; default 256 for b0/b1 and 512 for b2+ (CMNeXt).
        drop_path_rate: stochastic depth of the last camera block (and PPX block); 0.1.
        center_only: MiT + head on ``views[:, 0]``; FoP-ASM, FRM and FFM flags are then ignored.
        bug_compat: reproduce the released CMNeXt's reshape of the views in the restore step (§3.2.6).
        camera_norm_eps: the eps of every LayerNorm in the camera branch; None keeps official SegFormer's
            (and timm's) 1e-6 in the blocks and stage norms and 1e-5 in the patch embeddings and
            attention reductions; 1e-5 everywhere is DELIVER's released CMNeXt. ``bug_compat=True,
            camera_norm_eps=1e-5`` is the released code (the training scripts' ``--released-cmnext``).
        **fopasm_options: passed to :class:`fopasm.FoPASM` (``marker``, ``manifold``, ``regularization``,
            ``reg_weight``, ``merge``, ``gamma_init``, ``drop``, ...).

    Returns:
        An :class:`LFX` whose ``forward(views (b, S, 3, H, W))`` gives :class:`LFXOutput`.

    Raises:
        FoPASMError: an invalid option; TypeError: an unknown FoP-ASM option; FileNotFoundError: no
        checkpoint at ``pretrained``.

    Example:
        >>> model = build_lfx("seg", "b0", num_views=3, num_classes=5)
        >>> out = model(torch.randn(1, 3, 3, 64, 64))
        >>> tuple(out.logits.shape), tuple(out.reg_loss.shape)
        ((1, 5, 64, 64), ())
    """
    if task not in TASKS:
        raise FoPASMError(f"task must be one of {TASKS}, got task={task!r}")
    if task == "sod":
        if num_classes not in (None, 1):
            raise FoPASMError(
                f"task='sod' predicts one saliency channel; got num_classes={num_classes!r} "
                f"(leave it out or pass 1)"
            )
        num_classes = 1
    elif num_classes is None:
        num_classes = 14
    model = LFX(
        variant,
        task=task,
        num_views=num_views,
        num_classes=num_classes,
        fopasm=fopasm,
        fopasm_stages=fopasm_stages,
        frm=frm,
        ffm=ffm,
        embed_dim=embed_dim,
        drop_path_rate=drop_path_rate,
        center_only=center_only,
        bug_compat=bug_compat,
        camera_norm_eps=camera_norm_eps,
        **fopasm_options,
    )
    model.pretrained_report = None
    if pretrained is not None:
        model.pretrained_report = load_mit_checkpoint(model, pretrained)
        print(model.pretrained_report)
    return model
