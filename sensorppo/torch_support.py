"""Which PyTorch the source tree runs on, checked once at import with a clear message.

The project pins ``torch==2.13.0`` (its CPU wheel) for installs; the source tree itself also runs on other
releases from :data:`MIN_TORCH` on (a GPU machine brings its own CUDA build). What sets the minimum:
``torch.get_autocast_dtype`` / ``torch.is_autocast_enabled(device)`` (2.4), ``generator=`` in
``torch.nn.init`` (2.1), the default-device context manager (2.0), and fused Adam on the CPU (2.4). The
private ``torch._fused_adam_`` kernel may disappear in a later release: :func:`fused_adam_available` tells,
and the optimizer falls back to the foreach arithmetic (equal up to float rounding) with a warning.
"""

from __future__ import annotations

import re

import torch

MIN_TORCH = (2, 4)


def torch_version(text: str | None = None) -> tuple[int, int]:
    """``(major, minor)`` of a torch version string (default: the installed one), e.g. ``2.11.0+cu130``."""
    match = re.match(r"(\d+)\.(\d+)", text if text is not None else torch.__version__)
    if match is None:
        raise RuntimeError(f"cannot read the torch version {text or torch.__version__!r}")
    return int(match.group(1)), int(match.group(2))


def check_torch(text: str | None = None) -> None:
    """Raise ``ImportError`` naming the installed and the needed version when torch is too old."""
    found = torch_version(text)
    if found < MIN_TORCH:
        raise ImportError(f"sensorppo needs torch >= {MIN_TORCH[0]}.{MIN_TORCH[1]}, found "
                          f"{text or torch.__version__} (it uses torch.get_autocast_dtype and fused CPU Adam); "
                          f"install the pinned release: pip install torch==2.13.0")


def fused_adam_available() -> bool:
    """Whether this torch has the fused Adam kernel the ``fused`` Adam setting calls."""
    return hasattr(torch, "_fused_adam_")
