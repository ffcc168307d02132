"""Session 38: a `perceived` checkpoint's held-basket twin (the same weights; perception.json with basket: held, written
by the package's own Perception.save, so it is the file `finetune-base` now assembles). usage: hold.py SRC_CKPT_DIR DST_CKPT_DIR"""

import shutil
import sys
from pathlib import Path

from dynagrasp_data.policies import checkpoint_hash
from dynagrasp_data.policies.perceived import Perception

src, dst = Path(sys.argv[1]), Path(sys.argv[2])
dst.mkdir(parents=True, exist_ok=True)
if not (dst / "pretrained_model").exists():
    shutil.copytree(src / "pretrained_model", dst / "pretrained_model")
    shutil.copy(src / "training_record.json", dst / "training_record.json")
p = Perception.load(dst / "pretrained_model")
Perception(p.net, {**p.config, "basket": "held"}).save(dst / "pretrained_model")
print(dst, checkpoint_hash(dst / "pretrained_model")[:12])
