"""Devices and precision: where the update and the rollout policy run, and the encoders' autocast.

MuJoCo and the env pipeline always run on the CPU. The PPO update runs on ``--device``; the rollout policy
runs there too or on a CPU copy of the weights (``--rollout-device``), synced after every update.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch

# Encoders whose per-step rollout forward has enough arithmetic to gain from a GPU (windows of L tokens
# through attention); the recurrent and MLP encoders run a handful of [K, 1, 128] matmuls per step, where
# a kernel launch costs more than the arithmetic, so their rollout stays on a CPU copy by default.
ROLLOUT_ON_DEVICE = frozenset({"transformer", "units", "gtrxl"})


def resolve_device(name: str) -> torch.device:
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto`` (CUDA when present) as a ``torch.device``; clear errors."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if not name.startswith("cuda"):
        raise ValueError(f"device must be cpu, cuda, cuda:N or auto, got {name!r}")
    if not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for, but this machine has no CUDA device "
                         f"(torch {torch.__version__}); use --device cpu or auto")
    dev = torch.device(name)
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"device {name!r} does not exist: this machine has {torch.cuda.device_count()} "
                         f"CUDA device(s), cuda:0 .. cuda:{torch.cuda.device_count() - 1}")
    return dev


def resolve_rollout_device(choice: str, encoder: str, device: torch.device,
                           precision: str = "fp32") -> torch.device:
    """The rollout policy's device: ``cpu``, ``device`` (the update's), or ``auto``.

    ``auto``: by encoder in fp32 (:data:`ROLLOUT_ON_DEVICE`); in bf16 always the update's device, because
    CPU and CUDA autocast cast different op lists (the rollout and the update would compute different
    functions, and the first minibatch's PPO ratio would not start at 1), and CPU bf16 is slow without
    AMX or AVX512-BF16.
    """
    if choice not in ("auto", "cpu", "device"):
        raise ValueError(f"rollout_device must be auto, cpu or device, got {choice!r}")
    if device.type == "cpu" or choice == "cpu":
        return torch.device("cpu")
    if choice == "device" or encoder in ROLLOUT_ON_DEVICE or precision != "fp32":
        return device
    return torch.device("cpu")


@contextlib.contextmanager
def encoder_autocast(precision: str, device: torch.device) -> Iterator[None]:
    """bf16 autocast for ``precision="bf16"`` (the encoders only); a no-op for fp32.

    Autocast's cache of bf16 weight copies is off: it lives until the *outermost* autocast region ends,
    and the update holds one (autocast off) around all its optimizer steps, so with the cache every
    minibatch after the first would compute with the first minibatch's weights (docs/devices.md).
    """
    if precision == "fp32":
        yield
    elif precision == "bf16":
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, cache_enabled=False):
            yield
    else:
        raise ValueError(f"precision must be fp32 or bf16, got {precision!r}")


def autocast_off(device_type: str) -> contextlib.AbstractContextManager:
    """A region computed in the tensors' own dtypes whatever autocast is active around it (the fp32
    recurrences); a no-op on device types without autocast (``meta`` in the device tests)."""
    if torch.amp.is_autocast_available(device_type):
        return torch.autocast(device_type=device_type, enabled=False)
    return contextlib.nullcontext()


def to_cpu(obj: Any) -> Any:
    """A copy of nested dicts / lists / tuples with every tensor on the CPU (checkpoints carry no device)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if type(obj) in (list, tuple):  # exact types: named tuples and other sequences are left as they are
        return type(obj)(to_cpu(v) for v in obj)
    return obj


def to_device(state: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """An encoder state dict moved to ``device``."""
    return {k: v.to(device) for k, v in state.items()}
