"""Random streams: the one convention (docs/DESIGN.md §2).

Every random stream of the pipeline is derived from ``run.seed`` and a *purpose* (a few integers or
strings naming what it is for) through ``np.random.SeedSequence([seed, *purpose])``, so streams are
independent of each other, of the number of processes and of the order in which they are created.

* :func:`rng` — a numpy Generator (``np.random.default_rng([seed, *purpose])`` is the same stream);
* :func:`torch_seed` / :func:`torch_generator` — the first 63 bits of the sequence's state, for torch.

Stage 3's streams (its initialization, the in-loop PnP's random proposals, validation) moved onto
:func:`torch_seed` with the re-measured default of 2026-12-18. Two torch seeds predate this module and are
kept as they are, so their stages' figures stay reproducible bit for bit: :func:`stage1_seed` (stage 1's
model initialization and its training generator) and :func:`stage4_solve_seed`. Move them onto
:func:`torch_seed` together with a re-measured default run. :func:`torch_global_rng` seeds torch's global
RNG for a block (initializers that draw from it), leaving the caller's state as it was.
"""
from __future__ import annotations

import hashlib
from contextlib import contextmanager

import numpy as np

__all__ = ["seed_sequence", "rng", "torch_seed", "torch_generator", "torch_global_rng", "stage1_seed",
           "stage3_init_seed", "stage3_pnp_seed", "stage3_eval_pnp_seed", "stage4_solve_seed", "crossfit_halves"]


def _word(x) -> int:
    if isinstance(x, str):         # a name: its first 8 bytes of sha256 (stable across runs and machines)
        return int.from_bytes(hashlib.sha256(x.encode()).digest()[:8], "little")
    x = int(x)
    if x < 0:
        raise ValueError(f"seed words must be >= 0, got {x}")
    return x


def seed_sequence(seed: int, *purpose) -> np.random.SeedSequence:
    """SeedSequence([seed, *purpose]); purpose words are non-negative ints or strings."""
    return np.random.SeedSequence([_word(seed), *(_word(p) for p in purpose)])


def rng(seed: int, *purpose) -> np.random.Generator:
    """The numpy stream of (seed, *purpose)."""
    return np.random.default_rng(seed_sequence(seed, *purpose))


def torch_seed(seed: int, *purpose) -> int:
    """A torch seed (63 bits) for the stream (seed, *purpose)."""
    return int(seed_sequence(seed, *purpose).generate_state(1, np.uint64)[0] >> np.uint64(1))


def torch_generator(seed: int, *purpose, device="cpu"):
    import torch
    return torch.Generator(device=device).manual_seed(torch_seed(seed, *purpose))


@contextmanager
def torch_global_rng(seed: int):
    """torch's global RNG seeded with ``seed`` inside the block (for initializers that draw from it, such as
    ``nn.Module`` constructors); the caller's RNG state is restored after it."""
    import torch
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def stage1_seed(seed: int) -> int:
    """The torch seed of stage 1's model initialization (:func:`torch_global_rng`) and of its training
    generator (rays and instances drawn per step): ``run.seed`` itself. Kept from before this module (see
    the module docstring)."""
    return int(seed)


def stage3_init_seed(seed: int) -> int:
    """The torch seed of the student's initialization (torch's global generator, set once before it is built)."""
    return torch_seed(seed, "stage3", "init")


def stage3_pnp_seed(seed: int, epoch: int, rank: int) -> int:
    """The torch seed of the stage-3 training PnP's proposals in ``epoch`` on ``rank`` (each rank solves
    its own rows with a generator of its own)."""
    return torch_seed(seed, "stage3", "pnp", epoch, rank)


def stage3_eval_pnp_seed(seed: int) -> int:
    """The torch seed of the stage-3 validation PnP."""
    return torch_seed(seed, "stage3", "eval_pnp")


def stage4_solve_seed(seed: int, name: str) -> int:
    """The torch seed of stage 4's batched PnP proposals for one source of one split (``name`` e.g.
    ``"val/student"``). Kept from before this module (see the module docstring)."""
    return int(seed) * 1_000_003 + sum((i + 1) * ord(c) for i, c in enumerate(name))


def crossfit_halves(seed: int, frame_ids) -> np.ndarray:
    """[F] 0 / 1: the half of each frame in stage 4's cross-fitted detector calibration, a seeded permutation
    of the sorted frame ids cut in two (the first ceil(F / 2) after permuting are half 0)."""
    ids = sorted(frame_ids)
    order = rng(seed, "stage4", "crossfit").permutation(len(ids))
    half = {ids[i]: int(k >= (len(ids) + 1) // 2) for k, i in enumerate(order)}
    return np.array([half[f] for f in frame_ids], np.int64)
