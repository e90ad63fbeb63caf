"""Every random stream comes from sensorppo.seeds, reproduces the values runs were made with, and no two
streams of one seed coincide."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from sensorppo import seeds
from sensorppo.failure import process
from sensorppo.nn.ensemble import SeedInit

SEED, EVAL_SEED = 3, 1_000_000


def _first_draws(s: int) -> dict[str, list[float]]:
    """The first three uniforms of every stream of training seed ``s``."""
    return {
        "init": torch.rand(3, generator=torch.Generator().manual_seed(seeds.init_seed(s))).tolist(),
        "noise": torch.rand(3, generator=seeds.noise_generator(s)).tolist(),
        "minibatch": seeds.minibatch_rng(s).random(3).tolist(),
        "failures": seeds.failure_rng(s).random(3).tolist(),
        "eval_failures": seeds.episode_failure_rng(EVAL_SEED, s, 0).random(3).tolist(),
        # gymnasium seeds an env's np_random with default_rng(seed)
        "env": np.random.default_rng(seeds.env_seed(s)).random(3).tolist(),
        "eval_env": np.random.default_rng(seeds.eval_env_seed(EVAL_SEED, s)).random(3).tolist(),
    }


# The values these streams gave before they moved here; committed results depend on them.
GOLDEN = {
    "init": [0.4641607403755188, 0.9508815407752991, 0.49528008699417114],
    "noise": [0.06279367208480835, 0.38968712091445923, 0.9794942736625671],
    "minibatch": [0.025540150665761763, 0.743307414363619, 0.8134414030342721],
    "failures": [0.4527720470700065, 0.06066421212829509, 0.18321440940854017],
    "eval_failures": [0.6352287025769303, 0.2989185147537966, 0.9065329729557744],
    "env": [0.08564916714362436, 0.2368105065960997, 0.8012744652063969],
    "eval_env": [0.6383106515474324, 0.5802748401508796, 0.5192489220711785],
}


def test_streams_reproduce_the_values_runs_were_made_with():
    assert _first_draws(SEED) == GOLDEN


@pytest.mark.parametrize("s", [0, 1, 7, 123_456])
def test_streams_equal_the_expressions_they_replace(s):
    old_noise = torch.Generator().manual_seed(s * 7_919 + 1)
    assert torch.equal(torch.randn(5, generator=seeds.noise_generator(s)), torch.randn(5, generator=old_noise))
    old_mb = np.random.default_rng([s, 2])
    assert seeds.minibatch_rng(s).bit_generator.state == old_mb.bit_generator.state
    old_fail = np.random.Generator(np.random.PCG64(np.random.SeedSequence([s, 0x5E45, 0])))
    assert seeds.failure_rng(s).bit_generator.state == old_fail.bit_generator.state
    old_eval = np.random.Generator(np.random.PCG64(np.random.SeedSequence([EVAL_SEED, 0xE7A1, s, 4])))
    assert seeds.episode_failure_rng(EVAL_SEED, s, 4).bit_generator.state == old_eval.bit_generator.state
    assert seeds.env_seed(s) == s and seeds.eval_env_seed(EVAL_SEED, s) == EVAL_SEED + s


def test_init_seed_is_what_the_ensemble_layers_use():
    for s, salt in itertools.product([0, 1, 5, 2**40], [0, 1, 3]):
        (gen,) = SeedInit([s], salt).generators
        assert gen.initial_seed() == seeds.init_seed(s, salt)
    assert seeds.init_seed(3, 0) == 3 * 1_000_003 + 12345


@pytest.mark.parametrize("s", range(6))
def test_streams_of_one_seed_are_pairwise_distinct(s):
    draws = _first_draws(s)
    for (a, x), (b, y) in itertools.combinations(draws.items(), 2):
        assert x != y, (s, a, b)
    assert seeds.init_seed(s) != seeds.noise_seed(s)


def test_failure_module_reexports_the_stream_functions():
    assert process.failure_rng is seeds.failure_rng
    assert process.episode_failure_rng is seeds.episode_failure_rng


def test_negative_seeds_are_rejected():
    with pytest.raises(ValueError, match="seed and stream"):
        seeds.failure_rng(-1)
    with pytest.raises(ValueError, match="eval_seed, train_seed and episode"):
        seeds.episode_failure_rng(0, -1, 0)
