"""Every random stream of a run, derived from the run seed in one place.

A run trains seeds ``s`` (``TrainConfig.seeds``); each seed's streams are its own, so seed ``s`` gives
the same numbers alone or inside an ensemble. The derivations are fixed: committed results and
checkpoints depend on them bit for bit, so a change here changes every result.

Streams of training seed ``s`` (``e``: the evaluation seed, default 1,000,000; ``k``: the episode index;
``manual_seed``: a fresh CPU ``torch.Generator().manual_seed``; entropy: of a numpy ``SeedSequence``):

| stream            | derivation                                                      | used by                  |
|-------------------|-----------------------------------------------------------------|--------------------------|
| parameter init    | ``manual_seed(init_seed(s, salt))``                             | ``SeedInit`` (salt 0)    |
| action noise      | ``noise_generator(s)``: ``manual_seed(7_919 s + 1)``            | ``Trainer`` rollouts     |
| minibatch order   | ``minibatch_rng(s)``: ``default_rng([s, 2])``                   | ``ppo_update``           |
| training env      | ``reset(seed=env_seed(s))`` = ``s``                             | ``EnvPipeline``          |
| training failures | ``failure_rng(s)``: entropy ``[s, 0x5E45, 0]``                  | ``EnvPipeline``, wrapper |
| evaluation env    | ``reset(seed=eval_env_seed(e, s))`` = ``e + s``                 | ``make_eval_pipeline``   |
| eval failures     | ``episode_failure_rng(e, s, k)``: entropy ``[e, 0xE7A1, s, k]`` | eval episode ``k``       |
| fault readings    | ``failure_rng(s, 1)``; eval: child 1 of episode ``k``'s seed    | ``FaultModel``           |
| delay jitter      | ``failure_rng(s, 2)``; eval: child 2 of episode ``k``'s seed    | ``TimingModel``          |
| bound episodes    | env seed ``e + i`` of start ``i``, masks ``failure_rng(e + i)`` | ``sensorppo.bound``      |
| dropout           | ``manual_seed(dropout_seed(s, i))`` in update ``i``             | ``ppo_update``           |
| bootstraps        | ``default_rng(seed)`` (report seed 0)                           | ``analysis.stats``       |

``init_seed(s, salt) = (1_000_003 s + 7919 salt + 12345) mod (2**63 - 1)`` is the formula of
``sensorppo.nn.ensemble._mix``, which builds the init generators itself; ``init_seed`` states it here
(a test checks that the two agree).

Why the streams of one seed never coincide: the two torch streams start from different integer seeds
(``1_000_003 s + 12345`` against ``7_919 s + 1``); the numpy streams come from different ``SeedSequence``
entropy (``s``, ``[s, 2]``, ``[s, 0x5E45, 0]``, ``[e, 0xE7A1, s, k]``), the domain tags keeping the
failure streams apart from gymnasium's ``default_rng(seed)`` env streams. Nothing here imports torch at
module level, so the standalone failure wrapper stays torch-free.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

NOISE_STREAM = 1
# Domain tag of the dropout streams (one per training seed and update).
DROPOUT_DOMAIN = 0xD409
MINIBATCH_STREAM = 2
# Domain tag mixed into the seed so failure streams never coincide with ``default_rng(seed)`` streams
# (which gymnasium uses to seed environments).
FAILURE_DOMAIN = 0x5E45
# A second domain tag for evaluation streams, so they never coincide with any training stream.
EVAL_DOMAIN = 0xE7A1


def init_seed(seed: int, salt: int = 0) -> int:
    """The ``torch.Generator`` seed that initializes seed ``seed``'s parameters (``salt`` tells apart
    generators of one seed); the formula of ``sensorppo.nn.ensemble._mix``."""
    return (int(seed) * 1_000_003 + 7919 * int(salt) + 12345) % (2**63 - 1)


def noise_seed(seed: int) -> int:
    """The ``torch.Generator`` seed of seed ``seed``'s action noise."""
    return int(seed) * 7_919 + NOISE_STREAM


def noise_generator(seed: int) -> torch.Generator:
    """Seed ``seed``'s action-noise generator (a CPU ``torch.Generator``)."""
    import torch

    return torch.Generator().manual_seed(noise_seed(seed))


def dropout_seed(seed: int, update: int) -> int:
    """The ``torch.Generator`` seed of seed ``seed``'s dropout masks in PPO update ``update`` (1-based).

    A fresh stream per update, derived from ``SeedSequence([seed, DROPOUT_DOMAIN, update])``: a resumed run
    draws what the uninterrupted run drew with no generator state to save, and a seed that stopped its
    epochs early (``target_kl``) draws the same later masks alone or inside an ensemble.
    """
    if seed < 0 or update < 0:
        raise ValueError(f"seed and update must be >= 0, got seed={seed}, update={update}")
    words = np.random.SeedSequence([int(seed), DROPOUT_DOMAIN, int(update)]).generate_state(2, np.uint64)
    return int((int(words[0]) << 1 ^ int(words[1])) % (2**63 - 1))


def minibatch_rng(seed: int) -> np.random.Generator:
    """Seed ``seed``'s minibatch-order generator."""
    return np.random.default_rng([int(seed), MINIBATCH_STREAM])


def env_seed(seed: int) -> int:
    """The env seed of training seed ``seed``: the seed itself."""
    return int(seed)


def eval_env_seed(eval_seed: int, seed: int) -> int:
    """The env seed that evaluates training seed ``seed``: ``eval_seed + seed``."""
    return int(eval_seed) + int(seed)


def failure_rng(seed: int, stream: int = 0) -> np.random.Generator:
    """The failure generator of run seed ``seed``; ``stream`` tells apart processes sharing a seed."""
    if seed < 0 or stream < 0:
        raise ValueError(f"seed and stream must be >= 0, got seed={seed}, stream={stream}")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), FAILURE_DOMAIN,
                                                                        int(stream)])))


def episode_failure_rng(eval_seed: int, train_seed: int, episode: int) -> np.random.Generator:
    """The failure generator of one evaluation episode, keyed by (evaluation seed, training seed, episode).

    Giving every evaluation episode its own stream makes the k-th episode of every policy face the same
    masks (common random numbers): one stream per env would drift apart as soon as episode lengths differ.
    """
    if min(eval_seed, train_seed, episode) < 0:
        raise ValueError(f"eval_seed, train_seed and episode must be >= 0, got {eval_seed}, {train_seed}, {episode}")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(
        [int(eval_seed), EVAL_DOMAIN, int(train_seed), int(episode)])))


BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")
"""numpy bit generators a saved generator state may name (a checkpoint is data: the name picks one of
these, never an arbitrary attribute of ``numpy.random``)."""


def restore_generator(state: dict) -> np.random.Generator:
    """A numpy generator continuing exactly from ``bit_generator.state`` (as saved in a checkpoint)."""
    name = state.get("bit_generator") if isinstance(state, dict) else None
    if name not in BIT_GENERATORS:
        raise ValueError(f"a saved generator state names bit generator {name!r}; known: {', '.join(BIT_GENERATORS)}")
    bit_gen = getattr(np.random, name)()
    bit_gen.state = state
    return np.random.Generator(bit_gen)
