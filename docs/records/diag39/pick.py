"""Session 39: choose DynaWM's start on validation seeds, by a rule written before either arm ran (session 34's):
`--wait-history` is adopted only if it wins by >= 5 episodes or at sign-test p < 0.2 against the ungated default,
paired by (task, seed); otherwise the default stays. Prints `wait` or `ungated`; writes the figures to OUT.
usage: pick.py UNGATED_DIR WAIT_DIR OUT.json"""
import json
import sys
from math import comb
from pathlib import Path


def rows(d):
    return {(r["task"], r["seed"]): bool(r["success"]) for r in map(json.loads, open(Path(d) / "episodes.jsonl"))}


u, w = rows(sys.argv[1]), rows(sys.argv[2])
if set(u) != set(w):
    sys.exit(f"the two rows cover different episodes ({len(u)} vs {len(w)}): finish both first")
won = sum(w[k] and not u[k] for k in u)
lost = sum(u[k] and not w[k] for k in u)
n = won + lost
p = min(1.0, 2 * sum(comb(n, i) for i in range(0, min(won, lost) + 1)) / 2**n) if n else 1.0
choice = "wait" if (won - lost >= 5 or (p < 0.2 and won > lost)) else "ungated"
per_task = {t: [sum(u[k] for k in u if k[0] == t), sum(w[k] for k in w if k[0] == t)] for t in sorted({k[0] for k in u})}
out = {"ungated": sum(u.values()), "wait": sum(w.values()), "episodes": len(u), "won": won, "lost": lost, "p": p,
       "choice": choice, "per_task_ungated_wait": per_task}
Path(sys.argv[3]).write_text(json.dumps(out, indent=1) + "\n")
print(choice)
