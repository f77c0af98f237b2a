"""The data's own discounted return-to-go (gamma 0.99), to read the critics' Q on the data against.

    .venv/bin/python reports/pointmaze-cpu-small/mc_return.py
"""
import numpy as np

from dmgdp_core.data import open_dataset

ds = open_dataset("runs/datasets/maze/pointmaze/umaze-v0")
G_all, G_first = [], []
for k, ep in enumerate(ds.iterate_episodes()):
    r = np.asarray(ep.rewards, float)
    g = np.zeros_like(r)
    acc = 0.0
    for t in range(len(r) - 1, -1, -1):
        acc = r[t] + 0.99 * acc
        g[t] = acc
    G_all.append(g)
    G_first.append(g[: len(r) // 3])
    if k > 1500:
        break
print("reward rate", np.mean(np.concatenate([np.asarray(e.rewards) for e in ds.iterate_episodes(range(500))])))
print("mean discounted return-to-go (gamma 0.99), all steps %.3f, first third of each episode %.3f"
      % (np.concatenate(G_all).mean(), np.concatenate(G_first).mean()))
