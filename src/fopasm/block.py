"""FoP-ASM: the FoP marker, the shared manifold subspace and the subspace regularization as one block.

LFX paper, Sec. III-D. The defaults reproduce the paper's overhead: for MiT-B2's stages
(64/128/320/512 channels) the block has 3.5K/11.1K/66.1K/167K parameters (0.248M in all) and the four
stages at 480x640 with 4 auxiliary views cost about 1.03 G multiply-accumulates.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.utils.checkpoint
from torch import Tensor, nn

from . import _flat
from ._flat import flat_block
from ._impl import get_impl, impl, standard_ops, use_blocked
from ._infer import infer_block, wants_infer
from ._ops import tracing
from ._update import InputFromOutput
from .functional import check_views
from .marker import FoPMarker, check_marker_options
from .subspace import ManifoldSubspace, SubspaceRegularization

__all__ = ["FoPASM", "FoPASMOutput"]


class FoPASMOutput(NamedTuple):
    """The modulated views and the stage's regularization loss (a NamedTuple, so it traces)."""

    center: Tensor  #: (b, c, h, w)
    aux: Tensor  #: (b, a, c, h, w)
    reg_loss: Tensor | None  #: 0-dim, lambda * L_reg of this stage (0 when regularization is off; None for ``need_loss=False``)


class FoPASM(nn.Module):
    """Field-of-Parallax Angular Subspace Modeling for one backbone stage.

    Every ablation of the paper is an option:

    ==========================  =====================================================================
    option                      paper
    ==========================  =====================================================================
    ``marker=False``            core components, Exp.1 ("FoP Marker" x): the auxiliary features
                                themselves enter the subspace as r_s (no Phi, no W_q/W_down/W_up)
    ``manifold=False``          core components, "Mani." x (also turns the regularization off)
    ``regularization=False``    core components, "S.Reg." x; ``reg_weight`` is lambda
    ``merge="cat"``             marker ablation Exp.1 (Concat(A_s, P_s), the equation as printed)
    ``mean_pool=False``         marker ablation Exp.2 ("Ch.P" x)
    ``lse_pool=False``          marker ablation Exp.3 ("So.P" x)
    ``marker_lowpass``          the optional low-pass on D_s (odd kernel, 0 = off)
    ``residual_lowpass``        k_r, the optional AvgPool on the subspace residual (0 = off)
    ``tau``, ``drop``           the log-sum-exp temperature (0.07) and the dropout on r^S (0.1)
    ``gamma_init``              gamma's initial value (0: a fresh block is exactly the identity)
    ``checkpoint``              not in the paper: recompute the block in backward (activation
                                checkpointing) instead of keeping its intermediate tensors
    ``embed_dim``, ``hidden_dim``, ``rank``   d = 16, W_down width C/4, k = max(C/16, 8)
    ==========================  =====================================================================

    Which stages carry a block (the stage-wise ablation) and the number of views (the auxiliary-view
    ablation) are chosen by whoever places the blocks: the same block serves any number of views.

    Two execution paths compute the same equations: whole tensors in few operators (GPUs, small maps,
    ``torch.compile``) and fused pixel-block Functions (large maps on the CPU); ``fopasm.impl`` and
    ``FOPASM_IMPL`` choose one, the default picks by device, size and mode (see :mod:`fopasm._impl`).

    Args:
        channels: feature channels ``c`` of the stage.

    Shapes:
        center ``(b, c, h, w)`` and aux ``(b, a, c, h, w)``, ``a >= 0`` (``aux=None`` means ``a = 0``),
        to a :class:`FoPASMOutput` of the same shapes.

    ``forward(center, aux, need_loss=False)`` returns ``reg_loss=None`` and, where it can, does not
    compute the loss (as ``nn.MultiheadAttention``'s ``need_weights``): for inference, where nothing
    reads it. The views are the same either way.

    ``forward(center, aux, inplace=True)`` lets the block write its outputs into the memory of
    ``center`` and ``aux`` where it can (as ``nn.ReLU(inplace=True)``): the returned views may then be
    the inputs, overwritten. Only the inference form on the CPU (no autograd) does so today, and not
    for tensors made in ``torch.inference_mode`` and passed outside it (PyTorch forbids writing those);
    every other path leaves the inputs alone. Pass it only for inputs nothing reads afterwards (a model's
    own intermediate maps, as ``LFX.forward`` in the examples does) and that do not share memory with
    each other; the values are the same either way.

    Example:
        >>> block = FoPASM(64)
        >>> out = block(torch.randn(2, 64, 16, 16), torch.randn(2, 4, 64, 16, 16))
        >>> out.center.shape, out.aux.shape, out.reg_loss.shape
        (torch.Size([2, 64, 16, 16]), torch.Size([2, 4, 64, 16, 16]), torch.Size([]))
    """

    def __init__(
        self,
        channels: int,
        *,
        embed_dim: int = 16,
        hidden_dim: int | None = None,
        rank: int | None = None,
        tau: float = 0.07,
        merge: str = "add",
        mean_pool: bool = True,
        lse_pool: bool = True,
        marker: bool = True,
        manifold: bool = True,
        regularization: bool = True,
        reg_weight: float = 1.0,
        marker_lowpass: int = 0,
        residual_lowpass: int = 0,
        drop: float = 0.1,
        gamma_init: float = 0.0,
        act_layer: type[nn.Module] = nn.GELU,
        bias: bool = True,
        checkpoint: bool = False,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        factory = {"device": device, "dtype": dtype}
        self.channels = channels
        self.checkpoint = checkpoint
        # Every option is checked, also those of the parts a switch turns off: a typo never passes silently.
        check_marker_options(channels, embed_dim=embed_dim, hidden_dim=hidden_dim, tau=tau, merge=merge,
                             mean_pool=mean_pool, lse_pool=lse_pool, lowpass=marker_lowpass)
        reg = SubspaceRegularization(reg_weight)
        self.marker = (
            FoPMarker(channels, embed_dim=embed_dim, hidden_dim=hidden_dim, tau=tau, merge=merge,
                      mean_pool=mean_pool, lse_pool=lse_pool, lowpass=marker_lowpass, act_layer=act_layer,
                      bias=bias, **factory)
            if marker else None
        )
        self.subspace = ManifoldSubspace(channels, rank=rank, drop=drop, lowpass=residual_lowpass,
                                         gamma_init=gamma_init, project=manifold, bias=bias, **factory)
        self.reg = reg if (regularization and manifold) else None

    @property
    def gamma(self) -> Tensor:
        """The learnable residual scale gamma of the block."""
        return self.subspace.gamma

    def forward(self, center: Tensor, aux: Tensor | None = None, *, need_loss: bool = True,
                inplace: bool = False) -> FoPASMOutput:
        if aux is None:
            aux = center.new_zeros((center.shape[0], 0, *center.shape[1:]))
        check_views(center, aux, self.channels)
        if center.numel() == 0:  # an empty batch: nothing to update, and the loss of no pixels is 0 (as subspace_loss's)
            return FoPASMOutput(center, aux, self._loss(center, None, need_loss))
        if self.checkpoint and torch.is_grad_enabled():
            # Keep only the inputs for backward and recompute the rest (dropout draws included), on the path
            # this call takes: backward runs outside a `with fopasm.impl(...)` that forced it (compiled, the
            # path is the flat one either way)
            if tracing():
                out = torch.utils.checkpoint.checkpoint(self._forward, center, aux, need_loss, use_reentrant=False)
            else:
                out = torch.utils.checkpoint.checkpoint(self._forward_on, get_impl(), center, aux, need_loss,
                                                        use_reentrant=False)
            return FoPASMOutput(*out)
        return self._forward(center, aux, need_loss, inplace)

    def _forward_on(self, path: str, center: Tensor, aux: Tensor, need_loss: bool) -> FoPASMOutput:
        with impl(path):
            return self._forward(center, aux, need_loss)

    def _forward(self, center: Tensor, aux: Tensor, need_loss: bool = True, inplace: bool = False) -> FoPASMOutput:
        # Every block call decides its path. Inside a model that decision's Python runs with its code and
        # objects out of the caches (~100 us a call measured so), so it reads the choice once and the
        # submodules from _modules (not through nn.Module.__getattr__); compiled, no choice (a guard on it).
        compiling = tracing()
        choice = None if compiling else get_impl()
        # fopasm.impl("autograd") or torch.func: none of the CPU's fused Functions
        standard = standard_ops(choice)
        infer = _flat.CPU_STEPS and not standard and wants_infer(self, center, aux, compiling)
        modules = self._modules
        # the marker on (without one, `marker` is an attribute None) and no residual low-pass
        fused = modules.get("marker") is not None and modules["subspace"].lowpass <= 1
        device = "cpu" if aux.is_cpu else aux.device.type
        blocked = fused and use_blocked(device, aux.numel(), compiling or standard, self.training,
                                        inference=infer, choice=choice)
        if infer and not blocked:
            # no autograd: residuals factored, outputs into the inputs' memory if allowed
            new_center, new_aux, loss = infer_block(self, center, aux, need_loss=need_loss, inplace=inplace)
            return FoPASMOutput(new_center, new_aux, self._loss(center, loss, need_loss))
        if fused and not blocked:
            # whole tensors, few operators
            new_center, new_aux, loss = flat_block(self, center, aux, need_loss=need_loss, standard=standard,
                                                   compiling=compiling)
            return FoPASMOutput(new_center, new_aux, self._loss(center, loss, need_loss))
        if fused:
            # The residuals stay factored (r_s = W_up g_s): see ManifoldSubspace.forward_factored.
            # In eager training the marker keeps no copy of aux: its backward rebuilds it from new_aux,
            # which whatever follows the block keeps (not inside checkpointing, which recomputes anyway).
            mk = self.marker
            linked = not (self.checkpoint or mk.lowpass > 1) and InputFromOutput.wanted(aux)
            link = InputFromOutput() if linked else None
            hidden = mk.hidden(center, aux, activate=False, link=link)
            new_center, new_aux, sse = self.subspace.forward_factored(
                center, aux, hidden, mk.up.weight[:, :, 0, 0], mk.up.bias, mk.act, link=link,
                sse=need_loss and self.reg is not None)
            if sse is None:  # not asked for (no regularization, or need_loss=False), or project=False
                return FoPASMOutput(new_center, new_aux, self._loss(center, None, need_loss))
            return FoPASMOutput(new_center, new_aux, self.reg.weight * sse / ((aux.shape[1] + 1) * center.numel()))
        residuals = aux if self.marker is None else self.marker(center, aux)
        out = self.subspace(center, aux, residuals)
        if self.reg is None or not need_loss:
            return FoPASMOutput(out.center, out.aux, self._loss(center, None, need_loss))
        return FoPASMOutput(out.center, out.aux, self.reg(out.r_star, out.r_proj))

    @classmethod
    def _loss(cls, center: Tensor, loss: Tensor | None, need_loss: bool) -> Tensor | None:
        """The loss a path returned: None if not needed, else zero where the path had none."""
        if not need_loss:
            return None
        return cls._zero_loss(center) if loss is None else loss

    @staticmethod
    def _zero_loss(center: Tensor) -> Tensor:
        """The dtype the loss has when on: float32, or float64 for float64 features."""
        return center.new_zeros((), dtype=torch.float64 if center.dtype == torch.float64 else torch.float32)

    def extra_repr(self) -> str:
        return f"channels={self.channels}, marker={self.marker is not None}, regularization={self.reg is not None}"
