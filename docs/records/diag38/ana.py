"""Summaries of perr.py logs: success per task; perception error by phase (EE distance to target), success vs failure."""

import json
import sys

import numpy as np

rows = [json.loads(l) for f in sys.argv[1:] for l in open(f) if l.startswith("{")]
tasks = sorted({r["task"] for r in rows})
for mode in sorted({r["mode"] for r in rows}):
    rs = [r for r in rows if r["mode"] == mode]
    print(
        f"{mode}: {sum(r['success'] for r in rs)}/{len(rs)}  "
        + " ".join(f"{t}:{sum(r['success'] for r in rs if r['task'] == t)}/{sum(r['task'] == t for r in rs)}" for t in tasks)
    )
rs = [r for r in rows if r["mode"] == "perceived"]


def q(a):
    return (
        "n=%4d med %5.1f p75 %6.1f p90 %6.1f mm  >50mm %4.1f%%"
        % (len(a), *(np.percentile(a, [50, 75, 90]) * 1000), 100 * np.mean(np.asarray(a) > 0.05))
        if len(a)
        else "n=0"
    )


for label, lo, hi in (("far >20cm", 0.2, 9), ("6-20cm", 0.06, 0.2), ("near <6cm", 0, 0.06)):
    for ok in (True, False):
        e = [c["err_t"] for r in rs if r["success"] == ok for c in r["chunks"] if lo <= c["d"] < hi]
        print(f"target err {label:10s} {'succ' if ok else 'fail'}: {q(e)}")
for ok in (True, False):
    e = [c["err_b"] for r in rs if r["success"] == ok for c in r["chunks"]]
    print(f"basket err {'succ' if ok else 'fail'}: {q(e)}")
# before the first time the EE gets within 6 cm (the approach), per episode: max error
for ok in (True, False):
    m = []
    for r in rs:
        if r["success"] != ok:
            continue
        pre = []
        for c in r["chunks"]:
            if c["d"] < 0.06:
                break
            pre.append(c["err_t"])
        if pre:
            m.append(max(pre))
    print(f"approach max target err {'succ' if ok else 'fail'}: {q(m)}")
