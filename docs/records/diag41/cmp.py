"""Session 41: two validation rows of one setting but another DynaWM checkpoint, paired by (task, seed)."""
import json
import sys
from collections import Counter
from math import comb
from pathlib import Path


def rows(d):
    return {(r["task"], r["seed"]): bool(r["success"]) for r in map(json.loads, open(Path(d) / "episodes.jsonl"))
            if r["arm"] == "dynawm" or len(sys.argv) > 3}


a, b = rows(sys.argv[1]), rows(sys.argv[2])
k = sorted(set(a) & set(b))
won = sum(b[x] and not a[x] for x in k)
lost = sum(a[x] and not b[x] for x in k)
n = won + lost
p = min(1.0, 2 * sum(comb(n, i) for i in range(min(won, lost) + 1)) / 2**n) if n else 1.0
print(f"{len(k)} paired episodes: A {sum(a[x] for x in k)}, B {sum(b[x] for x in k)}; B won {won}, lost {lost} (p {p:.2f})")
ta, tb = Counter(x[0] for x in k if a[x]), Counter(x[0] for x in k if b[x])
print(" ".join(f"{t}:{ta[t]}->{tb[t]}" for t in sorted({x[0] for x in k})))
