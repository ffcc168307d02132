"""Pair two eval results dirs (base arm) by (task, seed): counts per task, won/lost, sign test."""

import json
import sys
from math import comb


def load(d):
    return {(r["task"], r["seed"]): r["success"] for r in map(json.loads, open(d + "/episodes.jsonl")) if r["arm"] == "base"}


A, B = load(sys.argv[1]), load(sys.argv[2])
ks = sorted(k for k in A if k in B)
tasks = sorted({k[0] for k in ks})
won = sum(B[k] and not A[k] for k in ks)
lost = sum(A[k] and not B[k] for k in ks)
n = won + lost
p = min(1.0, 2 * sum(comb(n, i) for i in range(0, min(won, lost) + 1)) / 2**n) if n else 1.0
print(
    f"paired n={len(ks)}: A {sum(A[k] for k in ks)} ({100 * sum(A[k] for k in ks) / len(ks):.2f} %), B {sum(B[k] for k in ks)} ({100 * sum(B[k] for k in ks) / len(ks):.2f} %); B won {won}, lost {lost}; sign test p={p:.2g}"
)
print(
    " | ".join(
        f"{t} {sum(A[k] for k in ks if k[0] == t)}->{sum(B[k] for k in ks if k[0] == t)}/{sum(k[0] == t for k in ks)}"
        for t in tasks
    )
)
