"""Session 42: success by the first target's drawn speed, rows paired by (task, seed); and the oracle gate on the
same pairs (row 1, or row 3 if given, below a speed; row 2 above). Usage: speed.py BASE_ROW DYNAWM_ROW [OTHER_ROW] (results or records dirs)."""
import json
import sys

EDGES = [0.0, 0.076, 0.107, 0.139, 1.0]


def load(d):
    return {(r["task"], r["seed"]): r for r in map(json.loads, open(d + "/episodes.jsonl"))}


rows = [load(d) for d in sys.argv[1:]]
keys = [k for k in rows[0] if all(k in r for r in rows)]
print(f"{len(keys)} pairs")
for lo, hi in zip(EDGES[:-1], EDGES[1:], strict=True):
    ks = [k for k in keys if lo <= rows[0][k]["target_speed"] < hi]
    print(f"{lo:.3f}-{hi:.3f} ({len(ks)}): " + " / ".join(str(sum(r[k]["success"] for k in ks)) for r in rows))
for cut in EDGES[1:-1]:
    gate = sum((rows[1] if rows[0][k]["target_speed"] >= cut else rows[0])[k]["success"] for k in keys)
    line = f"oracle gate at {cut}: rows 1 | 2: {gate} of {len(keys)}"
    if len(rows) > 2:  # the third row below the speed, the second above
        line += f"; rows 3 | 2: {sum((rows[1] if rows[0][k]['target_speed'] >= cut else rows[2])[k]['success'] for k in keys)}"
    print(line)
