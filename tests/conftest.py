"""Test-wide settings: one torch thread per process (2 threads are several times slower here)."""

import torch

torch.set_num_threads(1)
