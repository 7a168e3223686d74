"""Pure functions behind the FoP-ASM modules (LFX paper, Sec. III-D).

Shapes use einops notation: ``center: (b, c, h, w)``, ``aux: (b, a, c, h, w)`` with ``a = S - 1``
auxiliary views; view 1 of the paper is the center.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ._errors import FoPASMError
from ._impl import standard_ops
from ._ops import _EXP_FLOOR, ChannelPool

__all__ = ["angular_marker", "avg_lowpass", "check_kernel", "check_views", "subspace_loss"]

_MERGES = ("add", "cat")


def check_views(center: Tensor, aux: Tensor, channels: int | None = None) -> None:
    """Check that ``center`` (b, c, h, w) and ``aux`` (b, a, c, h, w) describe one set of views.

    Only shapes and dtypes are read, so the checks are static guards under ``torch.compile``.

    Raises:
        FoPASMError: wrong rank, channel count, batch or spatial size.
        TypeError: a non-floating dtype.
    """
    if center.dim() != 4:
        raise FoPASMError(f"center must be (b, c, h, w), got a {center.dim()}-d tensor of shape {tuple(center.shape)}")
    if aux.dim() != 5:
        raise FoPASMError(
            f"aux must be (b, a, c, h, w) with a = S - 1 auxiliary views, got a {aux.dim()}-d tensor of shape "
            f"{tuple(aux.shape)}; for a single view use aux.unsqueeze(1)"
        )
    if not center.is_floating_point() or not aux.is_floating_point():
        raise TypeError(f"center and aux must be floating point, got {center.dtype} and {aux.dtype}")
    if channels is not None and center.shape[1] != channels:
        raise FoPASMError(f"center has {center.shape[1]} channels, the module was built for channels={channels}")
    if aux.shape[0] != center.shape[0] or aux.shape[2:] != center.shape[1:]:
        raise FoPASMError(
            f"aux {tuple(aux.shape)} does not match center {tuple(center.shape)}: expected "
            f"(b, a, c, h, w) = ({center.shape[0]}, a, {', '.join(map(str, center.shape[1:]))})"
        )


def check_kernel(kernel_size: int, name: str) -> None:
    """A low-pass kernel is 0 (off), 1 (off) or an odd size, so the output keeps the input size."""
    if (not isinstance(kernel_size, int) or isinstance(kernel_size, bool) or kernel_size < 0
            or (kernel_size > 1 and kernel_size % 2 == 0)):
        raise FoPASMError(f"{name} must be 0 (off) or an odd kernel size >= 1, got {name}={kernel_size!r}")


def avg_lowpass(x: Tensor, kernel_size: int) -> Tensor:
    """Average pooling with stride 1 and the same output size over the last two dims (``k <= 1``: identity).

    Borders average only the pixels inside the image (``count_include_pad=False``).
    """
    check_kernel(kernel_size, "kernel_size")
    if kernel_size <= 1 or x.numel() == 0:
        return x
    lead = x.shape[:-3]
    y = F.avg_pool2d(x.flatten(0, -4) if x.dim() > 4 else x, kernel_size, 1, kernel_size // 2,
                     count_include_pad=False)
    return y.unflatten(0, lead) if x.dim() > 4 else y


def _pooled_marker(d: Tensor, dim: int, tau: float, mean_pool: bool, lse_pool: bool, merge: str,
                  floor: bool = False) -> Tensor:
    """Phi from ``D = X_s - X_c`` in standard operators, pooled over the channels at ``dim`` (kept, size 1 or 2).

    ``A = mean_c D`` and ``P = tau logsumexp_c(D / tau)``, the log-sum-exp in float32 for float16 ``D``
    (``D / tau`` overflows it for ``|D| > 4.6e3``); the result in ``D``'s dtype. ``floor``: first raise every
    ``D / tau`` to at least ``e^-80`` below its row's largest (in place, outside autograd), so that ``exp`` never
    computes a subnormal result, slow on x86; a floored term's gradient, its softmax weight, is below ``e^-80``
    either way.
    """
    lse = None
    if lse_pool:
        scaled = (d.float() if d.dtype == torch.float16 else d) * (1.0 / tau)
        if floor:
            with torch.no_grad():
                torch.maximum(scaled, scaled.amax(dim=dim, keepdim=True).add_(_EXP_FLOOR), out=scaled)
        lse = torch.logsumexp(scaled, dim=dim, keepdim=True)
    mean = d.mean(dim=dim, keepdim=True) if mean_pool else None
    if lse is None:
        return mean
    if mean is not None and merge == "add":
        return torch.add(mean, lse, alpha=tau).to(d.dtype)  # A + P in one step
    lse = (lse * tau).to(d.dtype)
    return lse if mean is None else torch.cat([mean, lse], dim=dim)


def angular_marker(
    center: Tensor,
    aux: Tensor,
    *,
    tau: float = 0.07,
    merge: str = "add",
    lowpass: int = 0,
    mean_pool: bool = True,
    lse_pool: bool = True,
) -> Tensor:
    """The FoP angular marker Phi_s of every auxiliary view (Eq. for D_s, A_s, P_s and Phi_s).

    ``D_s = X_s - X_c``, optionally low-passed; ``A_s`` is its channel mean and
    ``P_s = tau * logsumexp_c(D_s / tau)``. ``merge="add"`` gives ``Phi_s = A_s + P_s`` (the full LFX
    row of the marker ablation), ``"cat"`` gives ``Concat(A_s, P_s)`` (the equation as printed).

    The log-sum-exp is evaluated as ``m + tau * log(sum_c(exp((D - m) / tau)))`` with ``m = max_c D``:
    every exponent is <= 0, so it is finite for any finite ``D`` in every floating dtype (``D / tau``
    alone overflows float16 for ``|D| > 4.6e3``). Exponents are floored at -80, where a term is
    below float32 and float64 resolution against the largest term (1); see :mod:`fopasm._ops`. ``D``
    and the exponentials are not kept for backward: it recomputes them from the inputs.

    Args:
        center: ``(b, c, h, w)`` center-view feature X_c.
        aux: ``(b, a, c, h, w)`` auxiliary-view features X_2..X_S; ``a`` may be 0.
        tau: temperature of the log-sum-exp pooling, > 0.
        merge: ``"add"`` or ``"cat"``; ignored when only one pooling is on.
        lowpass: odd kernel of the average-pooling low-pass on ``D_s``; 0 or 1 is off.
        mean_pool: include ``A_s`` ("Ch.P" in the marker ablation).
        lse_pool: include ``P_s`` ("So.P" in the marker ablation).

    Returns:
        ``(b, a, 1, h, w)``, or ``(b, a, 2, h, w)`` for ``merge="cat"`` with both poolings.

    Example:
        >>> phi = angular_marker(torch.randn(2, 8, 4, 4), torch.randn(2, 3, 8, 4, 4))
        >>> phi.shape
        torch.Size([2, 3, 1, 4, 4])
    """
    if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not tau > 0:
        raise FoPASMError(f"tau must be a number > 0, got tau={tau!r}")
    if merge not in _MERGES:
        raise FoPASMError(f"merge must be one of {_MERGES}, got merge={merge!r}")
    check_kernel(lowpass, "lowpass")
    if not (mean_pool or lse_pool):
        raise FoPASMError("the marker needs at least one pooling: got mean_pool=False and lse_pool=False")
    check_views(center, aux)
    if standard_ops():  # fopasm.impl("autograd"), torch.func: standard operators, differentiable to any order
        return _pooled_marker(avg_lowpass(aux - center.unsqueeze(1), lowpass), 2, tau, mean_pool, lse_pool, merge)
    if lowpass > 1:
        x, x1 = avg_lowpass(aux - center.unsqueeze(1), lowpass).flatten(-2), None
    else:  # D = X_s - X_c is formed inside the pooling and never kept for backward
        x, x1 = aux.flatten(-2), center.flatten(-2).unsqueeze(1)
    pooled = ChannelPool.apply(x, x1, float(tau), mean_pool, lse_pool)  # (b, a, m, h*w)
    if mean_pool and lse_pool and merge == "add":
        pooled = pooled[..., :1, :] + pooled[..., 1:, :]
    return pooled.unflatten(-1, aux.shape[-2:])


def subspace_loss(r_star: Tensor, r_proj: Tensor) -> Tensor:
    """Subspace regularization of one stage: ``||r* - r^S||_F^2 / |Omega|`` with ``|Omega| = S*C*H*W``.

    Averaged over the batch as well, so the value does not grow with the batch size. Computed in
    float32 (or float64) whatever the input dtype.

    Args:
        r_star: ``(b, s, c, h, w)`` the center feature and the angular residuals.
        r_proj: the same shape, their reconstruction through the shared subspace (before dropout).

    Returns:
        A 0-dim tensor, >= 0.
    """
    if r_star.shape != r_proj.shape:
        raise FoPASMError(f"r_star {tuple(r_star.shape)} and r_proj {tuple(r_proj.shape)} must have the same shape")
    diff = (r_star - r_proj).flatten()
    if diff.dtype in (torch.float16, torch.bfloat16):
        diff = diff.float()
    # A dot product: the same sum of squares as mse_loss, three times faster on CPU.
    return torch.dot(diff, diff) / max(diff.numel(), 1)
