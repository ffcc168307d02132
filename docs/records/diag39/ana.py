import json
import sys

import numpy as np

for f in sys.argv[1:]:
    for l in open(f):
        r = json.loads(l)
        L = np.array(r["log"])
        ee, b, g, fw = L[:, 1:4], L[:, 4:7], L[:, 7], L[:, 8]
        d = np.linalg.norm(ee - b, axis=1)
        close = np.where(g > 0.5)[0]
        lift = np.where(b[:, 2] > 0.06)[0]
        print(r["arm"], r["seed"], r["success"], r["steps"], "min d %.3f at %d" % (d.min(), d.argmin()),
              "first close", close[0] if len(close) else None, "n closed", len(close),
              "lift from", lift[0] if len(lift) else None, "max z %.3f" % b[:, 2].max(), "ee z0 %.3f" % ee[0, 2])
