"""FoP marker: per-view angular markers and the conditional angular residual (LFX, Sec. III-D (1)).

For every auxiliary view s = 2..S, with weights shared across views:

    D_s = X_s - X_c                                  view difference (optionally low-passed)
    A_s = mean_c D_s,  P_s = tau * logsumexp_c(D_s / tau)
    Phi_s = A_s + P_s  (merge="add")  or  Concat(A_s, P_s)  (merge="cat")
    Z_s = W_q(Phi_s)                                 1x1 conv to embed_dim channels
    r_s = W_up(act(W_down([Z_s, X_s])))             the angular residual, (c, h, w)
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ._errors import FoPASMError
from ._impl import standard_ops
from ._ops import MarkerHidden, proj
from ._update import InputFromOutput
from .functional import angular_marker, check_kernel, check_views

__all__ = ["FoPMarker", "check_marker_options"]


def _add_optional(a: Tensor | None, b: Tensor | None) -> Tensor | None:
    if a is None:
        return b
    return a if b is None else a + b


def _positive_int(value: object, name: str) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise FoPASMError(f"{name} must be a positive int, got {name}={value!r}")


def check_marker_options(
    channels: int, *, embed_dim: int, hidden_dim: int | None, tau: float, merge: str, mean_pool: bool,
    lse_pool: bool, lowpass: int,
) -> int:
    """Validate the marker's options (also when a block is built without the marker); return ``hidden_dim``."""
    _positive_int(channels, "channels")
    _positive_int(embed_dim, "embed_dim")
    hidden_dim = max(channels // 4, 1) if hidden_dim is None else hidden_dim
    _positive_int(hidden_dim, "hidden_dim")
    if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not tau > 0:
        raise FoPASMError(f"tau must be a number > 0, got tau={tau!r}")
    if merge not in ("add", "cat"):
        raise FoPASMError(f"merge must be 'add' or 'cat', got merge={merge!r}")
    if not (mean_pool or lse_pool):
        raise FoPASMError("the marker needs a pooling: mean_pool and lse_pool cannot both be False")
    check_kernel(lowpass, "lowpass")
    return hidden_dim


class FoPMarker(nn.Module):
    """Angular markers of the auxiliary views and their conditional residuals.

    Views are folded into the batch, so one call serves any number of auxiliary views ``a >= 0``.

    Args:
        channels: feature channels ``c`` of the stage.
        embed_dim: ``d``, channels of ``Z_s = W_q(Phi_s)``.
        hidden_dim: hidden width of ``W_down``/``W_up``; default ``channels // 4`` (at least 1).
        tau: log-sum-exp temperature (0.07 in the paper).
        merge: ``"add"`` (``Phi = A + P``, LFX row of the marker ablation table) or ``"cat"`` (Exp.1).
        mean_pool: use the channel mean ``A_s`` ("Ch.P"; off = marker ablation Exp.2).
        lse_pool: use the log-sum-exp ``P_s`` ("So.P"; off = marker ablation Exp.3).
        lowpass: odd kernel of the average-pool low-pass on ``D_s``; 0 = off.
        act_layer: the activation sigma between ``W_down`` and ``W_up``.
        bias: biases on the 1x1 convolutions.

    Shapes:
        center: ``(b, c, h, w)``; aux: ``(b, a, c, h, w)`` -> residuals ``(b, a, c, h, w)``.

    Example:
        >>> marker = FoPMarker(32)
        >>> marker(torch.randn(2, 32, 8, 8), torch.randn(2, 4, 32, 8, 8)).shape
        torch.Size([2, 4, 32, 8, 8])
    """

    def __init__(
        self,
        channels: int,
        *,
        embed_dim: int = 16,
        hidden_dim: int | None = None,
        tau: float = 0.07,
        merge: str = "add",
        mean_pool: bool = True,
        lse_pool: bool = True,
        lowpass: int = 0,
        act_layer: type[nn.Module] = nn.GELU,
        bias: bool = True,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        hidden_dim = check_marker_options(channels, embed_dim=embed_dim, hidden_dim=hidden_dim, tau=tau, merge=merge,
                                          mean_pool=mean_pool, lse_pool=lse_pool, lowpass=lowpass)
        self.channels, self.embed_dim, self.hidden_dim = channels, embed_dim, hidden_dim
        self.tau, self.merge, self.mean_pool, self.lse_pool, self.lowpass = tau, merge, mean_pool, lse_pool, lowpass
        marker_channels = 2 if (merge == "cat" and mean_pool and lse_pool) else 1
        factory = {"device": device, "dtype": dtype}
        self.proj = nn.Conv2d(marker_channels, embed_dim, 1, bias=bias, **factory)  # W_q
        self.down = nn.Conv2d(embed_dim + channels, hidden_dim, 1, bias=bias, **factory)  # W_down on [Z, X]
        self.act = act_layer()
        self.up = nn.Conv2d(hidden_dim, channels, 1, bias=bias, **factory)  # W_up

    def angular_marker(self, center: Tensor, aux: Tensor) -> Tensor:
        """Phi_s for every auxiliary view: ``(b, a, 1 or 2, h, w)`` (what the paper's Fig. 2 shows)."""
        return angular_marker(center, aux, tau=self.tau, merge=self.merge, lowpass=self.lowpass,
                              mean_pool=self.mean_pool, lse_pool=self.lse_pool)

    def _folded_weights(self) -> tuple[Tensor, Tensor, Tensor | None]:
        """``W_down([Z, X])`` with ``Z = W_q(Phi)``, split by input channels: ``w_x X + w_phi Phi + bias``.

        The same map as the equation without materialising Z or the concatenation; Phi has 1-2 channels,
        so folding W_q costs nothing and saves two passes over a ``(b*a, d, h, w)`` tensor.
        """
        w_z, w_x = self.down.weight[:, : self.embed_dim, 0, 0], self.down.weight[:, self.embed_dim:, 0, 0]
        w_phi = w_z @ self.proj.weight[:, :, 0, 0]
        bias = _add_optional(self.down.bias, None if self.proj.bias is None else w_z @ self.proj.bias)
        return w_x, w_phi, bias

    def hidden(
        self, center: Tensor, aux: Tensor, activate: bool = True, link: InputFromOutput | None = None,
    ) -> Tensor:
        """``g_s = act(W_down([Z_s, X_s]))`` of every auxiliary view, pixels flattened: ``(b, a, hidden_dim, h*w)``.

        The residual is ``r_s = W_up g_s``; :class:`~fopasm.FoPASM` keeps it in this factored form.
        ``activate=False`` returns the pre-activation ``W_down([Z_s, X_s])``. ``link``: see
        :meth:`ManifoldSubspace.forward_factored <fopasm.ManifoldSubspace.forward_factored>`.
        """
        check_views(center, aux, self.channels)
        w_x, w_phi, bias = self._folded_weights()
        x, x1 = aux.flatten(-2), center.flatten(-2)
        # the low-pass acts on D itself, and standard operators are asked for (fopasm.impl("autograd"), torch.func):
        # pool the materialised D
        if self.lowpass > 1 or standard_ops():
            phi = self.angular_marker(center, aux).flatten(-2)
            h = proj(w_x, x) + proj(w_phi, phi)
            h = h if bias is None else h + bias[:, None]
        else:
            h = MarkerHidden.apply(x, x1, w_x, w_phi, bias, self.tau, self.mean_pool, self.lse_pool,
                                   w_phi.shape[1] == 2, link)
        return self.act(h) if activate else h

    def forward(self, center: Tensor, aux: Tensor) -> Tensor:
        g = self.hidden(center, aux)
        r = proj(self.up.weight[:, :, 0, 0], g)
        r = r if self.up.bias is None else r + self.up.bias[:, None]
        return r.unflatten(-1, aux.shape[-2:])

    def extra_repr(self) -> str:
        return (f"channels={self.channels}, embed_dim={self.embed_dim}, hidden_dim={self.hidden_dim}, "
                f"tau={self.tau}, merge={self.merge!r}, mean_pool={self.mean_pool}, lse_pool={self.lse_pool}, "
                f"lowpass={self.lowpass}")
