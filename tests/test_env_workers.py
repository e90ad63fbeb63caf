"""``env_workers``: the K envs stepped in worker processes give the same bits as in the training process."""

from __future__ import annotations

import numpy as np
import pytest

from sensorppo.envs.pipeline import EnvPipeline
from sensorppo.envs.workers import split
from sensorppo.failure import get_preset


def _same(a, b) -> None:
    for name in ("obs", "reward", "terminated", "truncated"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
    assert a.episodes == b.episodes and a.nonfinite == b.nonfinite
    assert (a.final_obs is None) == (b.final_obs is None)
    if a.final_obs is not None:
        assert a.final_obs.tobytes() == b.final_obs.tobytes()


def _states_equal(a, b) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            _states_equal(a[key], b[key])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _states_equal(x, y)
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
    else:
        assert a == b


def test_split_is_contiguous_and_balanced():
    assert split(5, 2) == [range(0, 3), range(3, 5)]
    assert split(8, 8) == [range(i, i + 1) for i in range(8)]
    assert split(3, 1) == [range(0, 3)]
    for k, n in ((2, 3), (4, 0)):
        with pytest.raises(ValueError, match=f"env_workers must be between 1 and the number of seeds \\({k}\\)"):
            split(k, n)


@pytest.mark.parametrize("env_id,workers,kwargs", [
    ("Hopper-v4", 2, {}),                        # batched MuJoCo stepper inside each worker
    ("Hopper-v4", 3, {"batched_env": False}),    # a FastStepper per env inside each worker
    ("Pendulum-v1", 2, {}),                      # gymnasium's own env.step (float32 observations)
])
def test_workers_equal_in_process_and_resume_across_counts(env_id, workers, kwargs):
    seeds = [3, 4, 5]
    one = EnvPipeline(env_id, seeds, get_preset("paper"), **kwargs)
    many = EnvPipeline(env_id, seeds, get_preset("paper"), env_workers=workers, **kwargs)
    try:
        assert one.reset().tobytes() == many.reset().tobytes()
        rng = np.random.default_rng(0)
        actions = rng.uniform(-1.5, 1.5, size=(150, len(seeds), one.act_dim)) * one.act_high
        ends = 0
        for a in actions[:100]:
            r1, rn = one.step(a), many.step(a)
            _same(r1, rn)
            ends += len(r1.episodes)
        assert ends >= 3 or env_id == "Pendulum-v1"
        state = many.state_dict()
        _states_equal(state, one.state_dict())
        # A checkpoint of a run with workers resumes without them, and one without resumes with them
        # (after a reset, as the trainer does: gymnasium's env checker expects one before the first step).
        back = EnvPipeline(env_id, seeds, get_preset("paper"), **kwargs)
        back.reset()
        back.load_state_dict(state)
        again = EnvPipeline(env_id, seeds, get_preset("paper"), env_workers=workers, **kwargs)
        again.reset()
        again.load_state_dict(one.state_dict())
        for a in actions[100:]:
            r1 = one.step(a)
            for other in (many.step(a), back.step(a), again.step(a)):
                _same(r1, other)
        again.close()
        back.close()
    finally:
        many.close()
        one.close()


@pytest.mark.filterwarnings("ignore::UserWarning")  # gymnasium logs the worker's traceback as it shuts it down
def test_worker_errors_reach_the_training_process():
    pipe = EnvPipeline("Pendulum-v1", [0, 1], get_preset("paper"), env_workers=2)
    try:
        pipe.reset()
        # Worker 2 gets no action row: its IndexError is raised here (gymnasium re-raises the worker's).
        with pytest.raises(IndexError, match="out of bounds"):
            pipe._batched.step(np.zeros((1, 1)))
    finally:
        pipe.close()


def test_training_with_workers_equals_training_without(tmp_path):
    import json

    import pandas as pd
    import torch

    from sensorppo.config import TrainConfig
    from sensorppo.train import train

    def run(name: str, workers: int):
        torch.manual_seed(0)
        cfg = TrainConfig(env="Hopper-v4", failure="paper", num_seeds=2, total_steps=256, num_steps=128,
                          num_minibatches=2, update_epochs=1, run_dir=str(tmp_path / name), progress=False,
                          tensorboard=False, env_workers=workers)
        return train(cfg)

    one, two = run("one", 1), run("two", 2)
    for name in ("metrics.csv", "episodes.csv"):
        a, b = pd.read_csv(one / name), pd.read_csv(two / name)
        drop = [c for c in a.columns if "time" in c or c in ("sps", "wall_s")]
        pd.testing.assert_frame_equal(a.drop(columns=drop), b.drop(columns=drop), check_exact=True)
    recorded = json.loads((two / "config.json").read_text())
    assert recorded["env_workers"] == 2 and "env_workers" not in json.loads((one / "config.json").read_text())
    assert TrainConfig.from_dict(recorded).comparable() == TrainConfig.from_dict(
        json.loads((one / "config.json").read_text())).comparable()
