"""Session 41: does the held basket of an episode depend on which shards one cache-chunks process computes it with
(the batches its frames fall into)? The same episodes' held baskets from three shard sets, compared bit for bit."""
import sys
from pathlib import Path

import numpy as np

from dynagrasp_data.cache.store import ChunkStore
from dynagrasp_data.datasets import dataset_refs
from dynagrasp_data.policies import resolve_policy

W = Path("/work/m/w35")
ck = sys.argv[1] if len(sys.argv) > 1 else "fine"
tasks = ["base-1", "base-2", "speed-1", "speed-2", "speed-3", "speed-4", "speed-5", "speed-6"]
refs = dataset_refs(W / "data", tasks)
policy = resolve_policy("perceived", ck, None, W / "checkpoints-held", cacheable=True).build()
store = ChunkStore.open(W / f"caches-held-perceived-{ck}/perceived-{ck}.zarr", mode="r")
sets = [[4], [3, 4], [4, 6]]
got = [policy.held_baskets(refs, store, s, batch_size=16) for s in sets]
common = sorted(set(got[0]) & set(got[1]) & set(got[2]))
print(f"{len(common)} episodes in all three sets: {common[:4]} ...")
for name, g in zip(["[3,4]", "[4,6]"], got[1:], strict=True):
    diff = [k for k in common if not np.array_equal(got[0][k], g[k])]
    mx = max((float(np.abs(got[0][k] - g[k]).max()) for k in common), default=0.0)
    print(f"[4] vs {name}: {len(diff)} of {len(common)} episodes differ bitwise; max |diff| {mx:.3g} m")
