"""GPUs of a grid: the ``--gpus`` list of the local backend, its per-process assignment, Slurm GRES counts,
and the device a job will train on (which the dry run measures on).

Each backend gives a job's process its own GPUs: the local backend sets ``CUDA_VISIBLE_DEVICES`` to one
id of ``--gpus``; Ray sets it from the task's ``num_gpus``; Slurm from the job's GPU request. Inside the
job that GPU is ``cuda:0``, so ``[train] device = "cuda"`` is what a grid job asks for.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

# CUDA_VISIBLE_DEVICES accepts indices and the UUIDs nvidia-smi -L prints (GPU-..., MIG-...).
GPU_ID = re.compile(r"\d+|(?:GPU|MIG)-[0-9A-Za-z][0-9A-Za-z/-]*")
# The GPU count of a Slurm GRES string: gpu:2, gpu:a100:2, or gpu alone (one GPU).
GRES_GPU = re.compile(r"gpu(?::([^:,]+))?(?::(\d+))?")


class GpuError(ValueError):
    """A GPU flag or key has a value the grid cannot use; the message names the flag, value and what is allowed."""


def gpu_list_text(value: str | Sequence[str]) -> str:
    """The ``--gpus`` value as one comma-separated string (tyro gives a tuple, Python callers a string)."""
    return value if isinstance(value, str) else ",".join(str(v) for v in value)


def parse_gpu_list(value: str | Sequence[str], flag: str = "--gpus") -> tuple[str, ...]:
    """``"0,1"`` (or ``["0", "1"]``, ``["0,1"]``) -> ``("0", "1")``; malformed or duplicate ids are errors."""
    text = gpu_list_text(value)
    ids = [t.strip() for t in text.split(",")]
    allowed = ("a comma-separated list of GPU ids such as 0,1 (CUDA_VISIBLE_DEVICES indices, "
               "or GPU-/MIG- UUIDs from nvidia-smi -L)")
    if not any(ids):
        raise GpuError(f"{flag} {text!r} is empty; expected {allowed}")
    for gpu in ids:
        if not GPU_ID.fullmatch(gpu):
            raise GpuError(f"{flag} {text!r}: {gpu!r} is not a GPU id; expected {allowed}")
    seen: set[str] = set()
    for gpu in ids:
        if gpu in seen:
            raise GpuError(f"{flag} {text!r} lists GPU {gpu} twice; list each GPU once (several jobs share "
                           "a GPU when --workers is larger than the list)")
        seen.add(gpu)
    return tuple(ids)


def check_gpu_count(value: Any, flag: str) -> float:
    """A GPU count per job: a finite number >= 0 (fractions let jobs share a GPU); else an error."""
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value >= 0
    if not ok:
        raise GpuError(f"{flag} must be a number >= 0 (0: no GPU; 1: one GPU per job; 0.25: four jobs share "
                       f"a GPU on Ray), got {value!r}")
    return float(value)


def gres_gpu_count(gres: str | None) -> int | None:
    """GPUs a Slurm GRES string asks for (``gpu:a100:2`` -> 2, ``gpu`` -> 1); None when it names no gpu."""
    for part in (gres or "").split(","):
        match = GRES_GPU.fullmatch(part.strip())
        if match:
            kind, count = match.groups()
            if count is None and kind is not None and kind.isdigit():  # gpu:2 (no type)
                count = kind
            return int(count or 1)
    return None


def within_inherited_mask(gpus: Sequence[str], inherited: str | None, flag: str = "--gpus") -> tuple[str, ...]:
    """``--gpus`` ids as ``CUDA_VISIBLE_DEVICES`` values under an inherited mask.

    Inside a Slurm allocation or a container, ``CUDA_VISIBLE_DEVICES`` already names the GPUs this process
    may use (e.g. ``4,5``); a job's index ``1`` then means the second of those (``5``), never physical GPU 1.
    UUIDs pass through when the mask lists them. Without a mask (unset) the ids are used as they are; an
    empty mask means no GPU is visible, so any ``--gpus`` is an error.
    """
    if inherited is None:
        return tuple(gpus)
    visible = [v.strip() for v in inherited.split(",") if v.strip()]
    if not visible:
        raise GpuError(f"{flag} {','.join(gpus)}: CUDA_VISIBLE_DEVICES is empty here, so this process sees no "
                       f"GPU; unset it or run where GPUs are visible")
    out = []
    for gpu in gpus:
        if gpu.isdigit():
            if int(gpu) >= len(visible):
                raise GpuError(f"{flag} {','.join(gpus)}: GPU {gpu} does not exist under the inherited "
                               f"CUDA_VISIBLE_DEVICES={inherited} ({len(visible)} visible: indices 0.."
                               f"{len(visible) - 1} into that list)")
            out.append(visible[int(gpu)])
        elif gpu in visible:
            out.append(gpu)
        else:
            raise GpuError(f"{flag}: {gpu} is not among the inherited CUDA_VISIBLE_DEVICES={inherited}")
    return tuple(out)


def check_ray_task_gpus(device: str, environ: dict[str, str]) -> None:
    """A Ray task given no GPU sees ``CUDA_VISIBLE_DEVICES=""`` (recent Ray): a job that asks for CUDA
    there gets one clear error instead of CUDA's "no device" deep inside training."""
    if device.startswith("cuda") and environ.get("CUDA_VISIBLE_DEVICES") == "":
        raise GpuError(f"this Ray task was given no GPU (CUDA_VISIBLE_DEVICES is empty: the task declared "
                       f"num_gpus=0) but its device is {device!r}: pass --gpus-per-job (e.g. 1 or 0.25)")


class GpuSlots:
    """Assigns each starting job one GPU of a list: the one running the fewest jobs, ties in list order.

    Jobs therefore go round-robin over the list as they start, and a job starting after another ended
    takes the GPU that job freed, so no GPU runs two jobs while another runs none.
    """

    def __init__(self, gpus: Sequence[str]):
        if not gpus:
            raise GpuError("GpuSlots needs at least one GPU id")
        self.gpus = tuple(gpus)
        self.load = dict.fromkeys(self.gpus, 0)

    def acquire(self) -> str:
        gpu = min(self.gpus, key=lambda g: self.load[g])  # min keeps the first of equal loads
        self.load[gpu] += 1
        return gpu

    def release(self, gpu: str) -> None:
        self.load[gpu] = max(0, self.load[gpu] - 1)


# ---------------------------------------------------------------- devices


def cuda_index(device: str) -> int | None:
    """``cuda:2`` -> 2; None for ``cuda``, ``cpu`` and ``auto``."""
    if device.startswith("cuda:"):
        return int(device.split(":", 1)[1])
    return None


def wants_cuda(device: str, gpus_per_job: float, local_unpinned: bool) -> bool | None:
    """Whether a job with ``device`` trains on CUDA where it runs.

    True for ``cuda``/``cuda:N``, and for ``auto`` when the job is given a GPU. None for ``auto`` on the
    local backend without ``--gpus``: the job sees this machine's GPUs, so it does what this machine can.
    """
    if device.startswith("cuda"):
        return True
    if device == "auto":
        if gpus_per_job > 0:
            return True
        return None if local_unpinned else False
    return False


@dataclass(frozen=True)
class MeasureDevice:
    """Where the dry run measures, what the jobs will use, and a note when the two differ."""

    device: str
    """``cpu`` or ``cuda``: the probe training's TrainConfig.device."""
    label: str
    """The device in words, e.g. ``cuda:0 (NVIDIA H100 80GB HBM3)``."""
    jobs_on_cuda: bool
    note: str | None = None


def cpu_name() -> str:
    """The CPU model (``/proc/cpuinfo``), or ``platform.processor()``, or ``cpu``."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "cpu"


def measure_device(device: str, gpus_per_job: float, local_unpinned: bool,
                   cuda_available: bool | None = None) -> MeasureDevice:
    """The device the dry run measures on: the jobs' own when this machine has it, else the CPU, said plainly."""
    import torch

    if cuda_available is None:
        cuda_available = torch.cuda.is_available()
    want = wants_cuda(device, gpus_per_job, local_unpinned)
    cpu_label = f"cpu ({cpu_name()}, 1 thread)"
    if want is None:
        want = cuda_available
    if not want:
        return MeasureDevice("cpu", cpu_label, jobs_on_cuda=False)
    if cuda_available:
        name = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "CUDA device"
        return MeasureDevice("cuda", f"cuda:0 ({name})", jobs_on_cuda=True)
    note = (f"the jobs train on CUDA (device = {device!r}) but this machine has no CUDA device, so the "
            f"probe ran on the CPU: the estimate below is for {cpu_label}, NOT for the GPU the jobs will "
            "get; run --dry-run on a GPU machine for GPU numbers")
    return MeasureDevice("cpu", cpu_label, jobs_on_cuda=True, note=note)
