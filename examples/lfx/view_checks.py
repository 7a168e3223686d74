"""What :class:`~lfx.models.LFX` checks of its input views before any layer runs.

The rank, dtype and channels of ``(b, S, 3, H, W)``, the number of views the model was built for, and the
map sizes its layers need: MiT's spatial-reduction attention at every stage, and BatchNorm in training
mode at stage 4 (more than one value per channel). Each failure names the views' shape and what to change.
"""

from __future__ import annotations

from torch import Tensor, nn

from fopasm import FoPASMError

from .mit import MIT_SR_RATIOS

__all__ = ["check_views", "stage_sizes"]


def stage_sizes(size: int) -> list[int]:
    """Map sizes of the four stages along one axis (kernel 7/stride 4/padding 3, then 3/2/1): ceil(size / 4), ..."""
    sizes = [(size - 1) // 4 + 1]
    for _ in range(3):
        sizes.append((sizes[-1] - 1) // 2 + 1)
    return sizes


def _trains_stage4_batchnorm(model: nn.Module) -> bool:
    """Whether a BatchNorm layer of ``model`` at stage 4 (PPX's, FFM's, ...) is in training mode."""
    if model.center_only:  # MiT has none, and the head runs at stage 1's size
        return False
    stage4 = [mods[3] for name in ("hub", "ppx", "aux_norm", "frm", "ffm")
              if (mods := getattr(model, name, None)) is not None]
    return any(isinstance(m, nn.modules.batchnorm._BatchNorm) and m.training for s in stage4 for m in s.modules())


def check_views(model: nn.Module, views: Tensor) -> None:
    """Raise a clear error if ``views`` is not a ``(b, S, 3, H, W)`` input that ``model`` (an LFX) can take.

    Raises:
        TypeError: not a tensor, or not floating point.
        FoPASMError: the wrong rank, channel count or number of views; H or W too small for MiT; one value
            per channel at stage 4 while a BatchNorm there trains (batch 1, H and W up to 32).
    """
    if not isinstance(views, Tensor):
        raise TypeError(f"views must be a tensor (b, S, 3, H, W), got {type(views).__name__}")
    if views.dim() != 5:
        hint = "; add the view axis with views.unsqueeze(1)" if views.dim() == 4 else ""
        raise FoPASMError(
            f"views must be (b, S, 3, H, W) with view 0 the center, got a {views.dim()}-d "
            f"tensor of shape {tuple(views.shape)}{hint}"
        )
    if not views.is_floating_point():
        raise TypeError(f"views must be floating point, got {views.dtype}")
    b, s, c, h, w = views.shape
    if c != 3:
        raise FoPASMError(f"views must have 3 (RGB) channels per view, got {c} in shape {tuple(views.shape)}")
    if s < 1 or (not model.center_only and s < 2):
        raise FoPASMError(
            f"views has S={s} views; this model needs the center and at least one auxiliary "
            f"view (S >= 2), or build it with center_only=True"
        )
    if not model.center_only and s - 1 > model.num_aux_views:
        raise FoPASMError(
            f"views has S-1={s - 1} auxiliary views, but the model was built for at most "
            f"{model.num_aux_views} (num_views={model.num_aux_views + 1}); rebuild with "
            f"num_views={s} or pass fewer views"
        )
    maps = {"H": stage_sizes(h), "W": stage_sizes(w)}
    for name, size in (("H", h), ("W", w)):
        if any(n < sr for n, sr in zip(maps[name], MIT_SR_RATIOS)):
            raise FoPASMError(
                f"views {name}={size} is too small for MiT's spatial-reduction attention "
                f"(stage maps {maps[name]}, ratios {MIT_SR_RATIOS}); use {name} >= 29"
            )
    if b * maps["H"][-1] * maps["W"][-1] == 1 and _trains_stage4_batchnorm(model):
        # PyTorch's own error ("Expected more than 1 value per channel") names neither the stage nor the remedy
        raise FoPASMError(
            f"views of shape {tuple(views.shape)} give one value per channel at stage 4 (1x1 maps, batch "
            f"{b}), and BatchNorm in training mode needs more than one: train with a batch of 2 or more, or "
            f"views with H or W above 32 pixels (the stage-4 maps are ceil(H/32) x ceil(W/32))"
        )
