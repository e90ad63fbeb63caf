"""Dropout whose masks come from per-seed generators, so runs with dropout are reproducible.

Every mask element is drawn from 32 random bits. While a :class:`DropoutStreams` is active
(:func:`dropout_streams`), the bits of seed ``k`` come from seed ``k``'s own ``torch.Generator``: the mask
tensor's leading axis is the seed axis (or seeds folded outermost into it, ``[K * N, ...]``), and slice ``k``
is drawn from generator ``k`` alone. Seed ``s`` inside an ensemble then gets exactly the masks it gets
alone, and two runs of one config draw the same masks. ``ppo_update`` activates streams keyed by
(training seed, update index) (:func:`sensorppo.seeds.dropout_seed`), so a resumed run draws what the
uninterrupted run drew without any generator state in the checkpoint, and a seed stopped early by
``target_kl`` does not shift the draws of later updates.

Outside an active stream (an encoder used on its own in train mode), masks come from torch's global
generator, which ``torch.manual_seed`` replays.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import struct
from collections.abc import Callable, Iterator, Sequence

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

_ACTIVE: contextvars.ContextVar[DropoutStreams | None] = contextvars.ContextVar("dropout_streams", default=None)


class DropoutStreams:
    """One dropout generator per seed of an ensemble, created on each device the masks are drawn on.

    ``seeds``: the integer ``torch.Generator`` seed of each ensemble member, in ensemble order.
    """

    def __init__(self, generator_seeds: Sequence[int]):
        self.generator_seeds = [int(s) for s in generator_seeds]
        self._by_device: dict[str, list[torch.Generator]] = {}

    @property
    def k(self) -> int:
        return len(self.generator_seeds)

    def generators(self, device: torch.device | str | None) -> list[torch.Generator]:
        """The per-seed generators on ``device`` (made on first use, from the same integer seeds)."""
        dev = torch.device(device) if device is not None else torch.device("cpu")
        key = str(dev)
        if key not in self._by_device:
            self._by_device[key] = [torch.Generator(device=dev).manual_seed(s) for s in self.generator_seeds]
        return self._by_device[key]

    def get_state(self) -> dict[str, list[Tensor]]:
        """Every generator's state, per device (for replaying a stretch of draws)."""
        return {dev: [g.get_state() for g in gens] for dev, gens in self._by_device.items()}

    def set_state(self, state: dict[str, list[Tensor]]) -> None:
        """Restore what :meth:`get_state` returned."""
        for dev, states in state.items():
            for g, s in zip(self.generators(dev), states, strict=True):
                g.set_state(s)

    def bits(self, shape: Sequence[int], device: torch.device | str | None) -> Tensor:
        """Uniform int32 of ``shape``; seed ``k``'s contiguous ``1/K`` of the elements from generator ``k``."""
        k = self.k
        if not shape or shape[0] % k:
            raise ValueError(f"a dropout mask of shape {tuple(shape)} has no leading seed axis of {k} seeds: "
                             f"per-seed dropout needs the seed axis outermost ([K, ...] or [K * N, ...])")
        per_seed = math.prod(shape) // k
        words = torch.empty(k, (per_seed + 1) // 2, dtype=torch.int64, device=device)
        for row, gen in zip(words, self.generators(words.device), strict=True):
            row.random_(-(2**63), None, generator=gen)
        return words.view(torch.int32)[:, :per_seed].reshape(*shape)


@contextlib.contextmanager
def dropout_streams(streams: DropoutStreams | None) -> Iterator[DropoutStreams | None]:
    """Draw every dropout mask inside the block from ``streams`` (``None``: torch's global generator)."""
    token = _ACTIVE.set(streams)
    try:
        yield streams
    finally:
        _ACTIVE.reset(token)


def active_streams() -> DropoutStreams | None:
    """The streams masks are drawn from now, or ``None`` for torch's global generator."""
    return _ACTIVE.get()


def replayable_checkpoint(fn: Callable[..., Tensor], *args: Tensor) -> Tensor:
    """``torch.utils.checkpoint`` that replays the active dropout streams in the recomputation.

    torch's checkpoint restores only its own global generators; the per-seed streams are restored here, so
    the recomputed forward draws the masks the first forward drew, and the streams end where they were.
    """
    streams = active_streams()
    if streams is None:
        return checkpoint(fn, *args, use_reentrant=False)
    streams.generators(args[0].device)  # exist before the snapshot, so the first draws are replayed too
    start = streams.get_state()
    calls = [0]

    def run(*inner: Tensor) -> Tensor:
        calls[0] += 1
        if calls[0] == 1:
            return fn(*inner)
        after = streams.get_state()
        streams.set_state(start)
        try:
            with dropout_streams(streams):
                return fn(*inner)
        finally:
            streams.set_state(after)

    return checkpoint(run, *args, use_reentrant=False)


def dropout_mask(
    shape: Sequence[int], p: float, device: torch.device | str | None = None, keep_value: float | None = None
) -> Tensor:
    """Inverted-dropout multiplier of ``shape``: 0 with probability ``p``, else ``keep_value`` (float32; by
    default ``1 / (1 - p)``; 1.0 gives a 0/1 mask for callers that scale elsewhere).

    Every element is an independent draw with 32 random bits (``p`` is exact to 2^-32), from the active
    per-seed streams or torch's global generator (module docstring). On CPU this costs about a third of
    ``bernoulli_``: one 64-bit draw serves two elements, and the float mask is built in place in the random
    words' own storage (a 0/1 int32 comparison times the bit pattern of the kept value, read back as
    float32) instead of through a slow bool-to-float copy. A float mask then applies as a plain multiply,
    several times faster than ``where`` on a bool mask.
    """
    value = 1.0 / (1.0 - p) if keep_value is None else keep_value
    bits = _random_bits(shape, device)
    bits.ge_(_threshold(p)).mul_(_float_bits(value))  # 1 -> the kept value's bit pattern
    return bits.view(torch.float32)


DROPPED = -1e30
"""Pre-activation of a dropped unit in :func:`dropout_shift`: GELU and ReLU give exactly 0 there, with slope 0."""


def dropout_shift(shape: Sequence[int], p: float, device: torch.device | str | None = None) -> Tensor:
    """Dropout as an additive shift of a pre-activation: 0 where kept, :data:`DROPPED` with probability ``p``.

    ``act(a + shift)`` for an activation that is 0 with zero slope far left (GELU, ReLU) equals
    ``act(a) * keep`` in value and gradient (``a + shift`` rounds to ``shift`` for ``|a| < 3e22``), and
    autograd then keeps only the shifted pre-activation, no mask. The kept units still need the
    ``1 / (1 - p)`` scale. Draws as :func:`dropout_mask` does.
    """
    bits = _random_bits(shape, device)
    bits.lt_(_threshold(p)).mul_(_float_bits(DROPPED))
    return bits.view(torch.float32)


def _random_bits(shape: Sequence[int], device: torch.device | str | None) -> Tensor:
    """Uniform int32 over [-2^31, 2^31) of ``shape``: the two halves of 64-bit draws."""
    streams = _ACTIVE.get()
    if streams is not None:
        return streams.bits(shape, device)
    n = math.prod(shape)
    words = torch.empty((n + 1) // 2, dtype=torch.int64, device=device).random_(-(2**63), None)
    return words.view(torch.int32)[:n].view(*shape)


def _threshold(p: float) -> int:
    """``P(bits < threshold) = p`` to 2^-32 for :func:`_random_bits`."""
    return round(p * 2**32) - 2**31


def _float_bits(value: float) -> int:
    """The float32 bit pattern of ``value`` as a (signed) int32."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


class Dropout(nn.Module):
    """Inverted dropout (train mode only): ``x * mask`` with ``mask`` from :func:`dropout_mask`.

    Same distribution as ``nn.Dropout(p)``, a different draw pattern; the elements, and so the seeds of an
    ensemble tensor, are dropped independently. ``x`` has the seed axis outermost. Layers that fuse the
    mask into a neighbouring op use :attr:`active` and :meth:`mask` directly.
    """

    def __init__(self, p: float):
        super().__init__()
        self.p = float(p)

    @property
    def active(self) -> bool:
        """Whether a call drops anything (train mode and ``p > 0``)."""
        return self.training and self.p > 0.0

    def mask(self, like: Tensor) -> Tensor:
        """A fresh mask (0 or ``1 / (1 - p)``) shaped like ``like``, in its dtype (bf16 under autocast)."""
        mask = dropout_mask(like.shape, self.p, like.device)
        return mask if like.dtype == mask.dtype else mask.to(like.dtype)

    def forward(self, x: Tensor) -> Tensor:
        if not self.active:
            return x
        return x * self.mask(x)

    def extra_repr(self) -> str:
        return f"p={self.p}"
