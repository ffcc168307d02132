"""The seed ranges of the whole toolkit, disjoint and defined only here.

Every task draws its episodes from seeded generators (:mod:`dynagrasp_data.sim.episode`): collection uses
``COLLECT_SEEDS`` (0 .. 899,999), validation (checkpoint and threshold choices, DynaWM's closed-loop validation)
``VALIDATION_SEEDS`` (900,000 .. 999,999) and evaluation ``EVAL_SEEDS`` (1,000,000 .. 1,999,999). Datasets and
results record them (``SEED_RANGES``).
"""

COLLECT_SEEDS = range(0, 900_000)
VALIDATION_SEEDS = range(900_000, 1_000_000)
EVAL_SEEDS = range(1_000_000, 2_000_000)
SEED_RANGES = {
    "collection": [COLLECT_SEEDS.start, COLLECT_SEEDS.stop],
    "validation": [VALIDATION_SEEDS.start, VALIDATION_SEEDS.stop],
    "evaluation": [EVAL_SEEDS.start, EVAL_SEEDS.stop],
}
