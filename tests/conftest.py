"""Test-wide settings: one torch thread per process (2 threads are several times slower here)."""

import pytest
import torch

torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    """Tests marked ``gpu`` need CUDA: skipped (never failed) on machines without it."""
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)



@pytest.fixture(scope="session")
def tiny_encoder_runs(tmp_path_factory):
    """One tiny Hopper-v4 run per registered encoder, trained once for the whole session
    (:func:`shared_runs.train_tiny_encoder_runs`). Modules that write into a run take copies
    (:func:`shared_runs.copy_runs`)."""
    from shared_runs import train_tiny_encoder_runs

    return train_tiny_encoder_runs(tmp_path_factory.mktemp("tiny-encoder-runs"))
