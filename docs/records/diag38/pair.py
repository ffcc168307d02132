import json
import sys

A = {(r["task"], r["seed"]): r["success"] for r in map(json.loads, open(sys.argv[1]))}
B = {(r["task"], r["seed"]): r["success"] for r in map(json.loads, open(sys.argv[2]))}
ks = [k for k in A if k in B]
tasks = sorted({k[0] for k in ks})
print(
    f"n={len(ks)}  A {sum(A[k] for k in ks)}  B {sum(B[k] for k in ks)}  B won {sum(B[k] and not A[k] for k in ks)} lost {sum(A[k] and not B[k] for k in ks)}"
)
print(" ".join(f"{t}:{sum(A[k] for k in ks if k[0] == t)}->{sum(B[k] for k in ks if k[0] == t)}" for t in tasks))
