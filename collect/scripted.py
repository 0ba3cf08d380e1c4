"""Headless collection from a task's scripted expert, optionally in parallel worker processes.

Episodes use the scene seeds in the order given — consecutive seeds, `covering_seeds`, which spreads the
demonstrations over the task's randomization, or `spread_seeds`, which also reaches the ends of every range.
Workers run episodes; the parent process is the only writer and appends results in that order, so the dataset is
the same whatever the number of workers. Failed episodes are skipped (and the next seeds tried) unless failures
are kept.

Noise injection (``noise`` metres, DART-style): the robot executes the expert's action plus a smooth random offset
of the TCP position (an AR(1) process with standard deviation ``noise`` and correlation 0.7 per step, drawn from the
episode's seed), while the frame records the expert's own action. The demonstrations then visit states slightly off
the expert's path together with the action that leads back to it — the corrections a policy needs when its own
execution drifts.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dp3_toolkit.collect.recording import EpisodeBuffer
from dp3_toolkit.collect.sim.tasks import make_task
from dp3_toolkit.collect.sim.tasks.base import TaskConfig


@dataclass
class EpisodeResult:
    seed: int
    frames: dict[str, np.ndarray]
    success: bool
    start_time: float
    duration: float


NOISE_CORRELATION = 0.7


def run_expert_episode(task, seed: int, noise: float = 0.0) -> EpisodeResult:
    """One expert episode on ``task``, recorded frame by frame (with ``noise``, see the module docstring).

    It ends when the expert is done — or, if the task's config says ``terminate_on_success``, as soon as the
    task's detector fires — and counts as successful if the detector fired at any step."""
    obs, info = task.reset(seed=seed)
    expert = task.make_expert()
    expert.reset()
    buf = EpisodeBuffer()
    dt = 1.0 / task.config.control_hz
    success = False
    rng = np.random.default_rng([int(seed), 7])
    offset = np.zeros(3)
    innovation = noise * np.sqrt(1.0 - NOISE_CORRELATION**2)
    while True:
        action = expert.act()
        buf.add(obs, action, task.steps * dt)
        executed = action
        if noise > 0:
            offset = NOISE_CORRELATION * offset + rng.normal(0.0, innovation, 3)
            executed = action.copy()
            executed[:3] += offset
        obs, _, terminated, truncated, info = task.step(executed)
        success = success or bool(info["success"])  # the task's detector fired at some step
        if terminated or truncated or expert.done:
            break
    return EpisodeResult(seed, buf.arrays(), success, buf.start_time, len(buf) * dt)


def _worker(task_name: str, robot: str, config: TaskConfig, seeds: mp.Queue, results: mp.Queue,
            noise: float = 0.0) -> None:
    from dp3_toolkit.collect.sim.gl import choose_gl_backend

    choose_gl_backend()
    task = make_task(task_name, robot, config)
    while True:
        seed = seeds.get()
        if seed is None:
            break
        try:
            results.put(run_expert_episode(task, seed, noise))
        except Exception as exc:  # report, do not hang the parent
            results.put(("error", seed, f"{type(exc).__name__}: {exc}"))
    task.close()


def _scene_pool(task, first_seed: int, n: int, pool: int | None) -> tuple[list[int], np.ndarray, np.ndarray]:
    """The candidate seeds, their scene vectors and the pairwise distances between those."""
    seeds = list(range(first_seed, first_seed + (pool or 20 * n)))
    feats = np.array([task.scene_vector(s) for s in seeds])
    return seeds, feats, np.linalg.norm(feats[:, None] - feats[None], axis=2)


def _k_medoids(d: np.ndarray, n: int, iterations: int) -> list[int]:
    chosen = [int(np.argmin(d.sum(1)))]  # the most central scene
    while len(chosen) < min(n, len(d)):
        chosen.append(int(np.argmax(d[:, chosen].min(1))))
    for _ in range(iterations):  # k-medoids: each chosen scene moves to the medoid of the scenes nearest to it
        near = np.argmin(d[:, chosen], axis=1)
        moved = [int(np.flatnonzero(near == c)[np.argmin(d[np.ix_(near == c, near == c)].sum(1))])
                 for c in range(len(chosen))]
        if moved == chosen:
            break
        chosen = moved
    return chosen


def _in_order(seeds: list[int], chosen: list[int], d: np.ndarray) -> list[int]:
    """The chosen seeds, then the others nearest to a chosen one first."""
    rest = sorted(set(range(len(seeds))) - set(chosen), key=lambda k: d[k, chosen].min())
    return [seeds[k] for k in chosen + rest]


def covering_seeds(task, first_seed: int, n: int, pool: int | None = None, iterations: int = 50) -> list[int]:
    """Scene seeds ordered so that the first ``n`` spread over the task's randomization as evenly as possible.

    Each of ``pool`` candidate seeds (``first_seed …``, default 20 per episode) is described by where its
    placement falls in each of the task's declared randomization ranges (`Task.scene_vector`, 0…1 per range).
    The first ``n`` are the k-medoids of the pool (started from farthest point sampling): scenes such that a
    random new scene lies, on average, as close as possible to one of them — ten random placements often leave
    part of the range without a nearby demonstration, and a policy extrapolates there. The other candidates
    follow, nearest to the chosen ones first, so an expert failure falls back to a seed that covers the same part.
    """
    seeds, _, d = _scene_pool(task, first_seed, n, pool)
    return _in_order(seeds, _k_medoids(d, n, iterations), d)


def spread_seeds(task, first_seed: int, n: int, pool: int | None = None, rounds: int = 100) -> list[int]:
    """Scene seeds ordered so that the first ``n`` cover the task's randomization up to the edges of every range.

    The k-medoids of `covering_seeds` sit near the middle of the scenes they stand for, so each range's ends can be
    left without a demonstration nearer than ~0.2 of its width, where a policy must extrapolate. Here the chosen
    scenes also form, as nearly as the pool allows, a Latin hypercube: sorted along any one range, the i-th lies
    near the centre of the i-th of ``n`` equal strata, so both ends of every range lie within about 1/(2n) of a
    demonstration. The first ``n`` minimise (mean distance from a pool scene to its nearest chosen one) + (the
    largest distance of a range's sorted values from their strata centres, summed over the ranges), by best
    single swaps from the k-medoids; the other candidates follow as in `covering_seeds`.
    """
    seeds, feats, d = _scene_pool(task, first_seed, n, pool)
    k = min(n, len(seeds))
    strata = (np.arange(k) + 0.5) / k

    def cost(idx: list[int]) -> float:
        return float(d[:, idx].min(1).mean() + np.abs(np.sort(feats[idx], axis=0) - strata[:, None]).max(0).sum())

    chosen = _k_medoids(d, n, 50)
    best = cost(chosen)
    for _ in range(rounds):
        trial = min(((cost(chosen[:i] + [c] + chosen[i + 1:]), i, c) for i in range(k) for c in range(len(seeds))
                     if c not in chosen), default=None)
        if trial is None or trial[0] >= best - 1e-12:
            break
        best, i, c = trial
        chosen[i] = c
    return _in_order(seeds, chosen, d)


def scripted_episodes(
    task_name: str,
    robot: str,
    config: TaskConfig,
    *,
    seeds: Sequence[int],
    episodes: int,
    workers: int = 1,
    keep_failures: bool = False,
    on_attempt: Callable[[EpisodeResult], None] | None = None,
    noise: float = 0.0,
):
    """Try ``seeds`` in order and yield the `EpisodeResult`s to keep, in that order, until ``episodes`` are kept
    (or the seeds run out)."""
    seeds = list(seeds)
    max_attempts = len(seeds)
    kept = 0
    if workers <= 1:
        task = make_task(task_name, robot, config)
        try:
            for k in range(max_attempts):
                r = run_expert_episode(task, seeds[k], noise)
                if on_attempt:
                    on_attempt(r)
                if r.success or keep_failures:
                    kept += 1
                    yield r
                    if kept >= episodes:
                        return
        finally:
            task.close()
        return
    ctx = mp.get_context("spawn")
    queue_in: mp.Queue = ctx.Queue()
    results: mp.Queue = ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(task_name, robot, config, queue_in, results, noise), daemon=True)
             for _ in range(workers)]
    for p in procs:
        p.start()
    issued = 0
    pending: dict[int, Any] = {}
    k = 0  # the next attempt to hand out, in order
    try:
        while issued < min(max_attempts, episodes + workers):
            queue_in.put(seeds[issued])
            issued += 1
        while kept < episodes and k < max_attempts:
            while seeds[k] not in pending:
                try:
                    r = results.get(timeout=1.0)
                except queue.Empty:
                    if not any(p.is_alive() for p in procs):
                        raise RuntimeError("all collection workers died") from None
                    continue
                if isinstance(r, tuple):
                    raise RuntimeError(f"worker failed on seed {r[1]}: {r[2]}")
                pending[r.seed] = r
            r = pending.pop(seeds[k])
            k += 1
            if on_attempt:
                on_attempt(r)
            if r.success or keep_failures:
                kept += 1
                yield r
            # keep the workers busy: one more seed for each result consumed
            if issued < max_attempts and kept + len(pending) < episodes + workers:
                queue_in.put(seeds[issued])
                issued += 1
    finally:
        for _ in procs:
            queue_in.put(None)
        deadline = time.time() + 5
        for p in procs:
            p.join(timeout=max(0.1, deadline - time.time()))
            if p.is_alive():
                p.terminate()
