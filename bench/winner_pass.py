"""The point encoder's gradient-free winner pass with each arg-max form, alternating in one process.

Run: .venv/bin/python bench/winner_pass.py --data DATASET.zarr [--rounds 21]

The pass (`PointNetEncoder._winner_indices`) runs the per-point MLP over a training batch's clouds (128 windows ×
2 observation frames × 512 points, from ``--data`` as `dp3-train` draws them, normalized, encoder at its initial
weights) and takes each cloud's arg-max point per channel. Three forms of that last step, in rotating order each
round: **plain** — `x.max(dim=1).indices`, what the pass used before; **chunked** — `model._first_argmax`, the
same indices through chunk maxima (what it uses now; checked equal here every round); **values only** —
`x.amax(dim=1)`, which finds no indices, so the pass can go no faster than this with any arg-max. Medians over the
rounds, and each round's plain / chunked ratio, in a process that keeps freed memory as `dp3-train` does.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="a dp3-toolkit dataset (e.g. 10 scripted lift demos at 512 points)")
    ap.add_argument("--rounds", type=int, default=21)
    args = ap.parse_args()

    from dp3_toolkit.policy import model
    from dp3_toolkit.policy.train import TrainConfig, Trainer

    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(args.data, tmp, {"horizon": 4, "n_obs_steps": 2, "n_action_steps": 3},
                     TrainConfig(target_steps=1500, eval_episodes=0, device="cpu", seed=0), resume=False)
        windows = np.random.default_rng(0).permutation(len(tr.data))[: tr.cfg.batch_size]
        batch = tr.data.batch(windows, None)
        with torch.no_grad():
            pc = tr.policy.normalizer.normalize("point_cloud", batch["point_cloud"][..., :3])
        clouds = pc.reshape(-1, *pc.shape[-2:]).contiguous()
        encoder = tr.policy.obs_encoder.extractor

    chunked = model._first_argmax
    forms = {"plain": lambda x: x.max(dim=1).indices, "chunked": chunked, "values only": lambda x: x.amax(dim=1)}
    times: dict[str, list[float]] = {k: [] for k in forms}
    with torch.no_grad():
        for r in range(3 + args.rounds):
            names = list(forms)[r % 3:] + list(forms)[:r % 3]
            out = {}
            for name in names:
                model._first_argmax = forms[name]
                t0 = time.perf_counter()
                out[name] = encoder._winner_indices(clouds)
                if r >= 3:
                    times[name].append(time.perf_counter() - t0)
            model._first_argmax = chunked
            if not torch.equal(out["plain"], out["chunked"]):
                raise SystemExit("the chunked arg-max found other winners than the plain one")
    print(f"winner pass over {clouds.shape[0]} clouds × {clouds.shape[1]} points, {torch.get_num_threads()} threads, "
          f"{args.rounds} rounds; the same winners in every round")
    for name, ts in times.items():
        print(f"{name:12s} {1e3 * float(np.median(ts)):7.1f} ms (median), {1e3 * min(ts):6.1f}–{1e3 * max(ts):6.1f}")
    ratios = sorted(p / c for p, c in zip(times["plain"], times["chunked"]))
    print("plain / chunked per round: " + ", ".join(f"{x:.2f}" for x in ratios)
          + f"; median {float(np.median(ratios)):.2f}")


if __name__ == "__main__":
    main()
