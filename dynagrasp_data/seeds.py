"""The seed ranges of the whole toolkit, disjoint and defined only here.

Every task draws its episodes from seeded generators (:mod:`dynagrasp_data.sim.episode`). The ranges, by use:

* ``COLLECT_SEEDS`` (0 .. 899,999): the demonstrations (DynaGrasp-1600) and recovery data;
* ``VALIDATION_SEEDS`` (900,000 .. 999,999, split ``val``): checkpoint, threshold and variant choices, DynaWM's
  closed-loop validation;
* ``DEV_SEEDS`` (1,000,000 .. 1,999,999, split ``dev``): development evaluation, for diagnoses, ablations and
  comparisons while a method is being built; numbers on it have been looked at and are not final;
* ``TEST_SEEDS`` (2,000,000 .. 2,999,999, split ``test``): final numbers, one run per final setting of a base
  checkpoint, every run written to the results root's test ledger (:mod:`dynagrasp_data.eval.ledger`).

Datasets and results record them (``SEED_RANGES``); :func:`split_of` names the split a seed belongs to.
"""

COLLECT_SEEDS = range(0, 900_000)
VALIDATION_SEEDS = range(900_000, 1_000_000)
DEV_SEEDS = range(1_000_000, 2_000_000)
TEST_SEEDS = range(2_000_000, 3_000_000)
#: the evaluation splits, by the name ``--split`` takes
SPLITS = {"val": VALIDATION_SEEDS, "dev": DEV_SEEDS, "test": TEST_SEEDS}
SPLIT_NAMES = {"val": "validation", "dev": "development", "test": "test"}
SEED_RANGES = {
    "collection": [COLLECT_SEEDS.start, COLLECT_SEEDS.stop],
    "validation": [VALIDATION_SEEDS.start, VALIDATION_SEEDS.stop],
    "development": [DEV_SEEDS.start, DEV_SEEDS.stop],
    "test": [TEST_SEEDS.start, TEST_SEEDS.stop],
}


def split_of(seed: int) -> str:
    """The evaluation split (``val`` | ``dev`` | ``test``) seed ``seed`` belongs to, ``collect`` for a collection seed;
    ValueError outside every range."""
    if int(seed) in COLLECT_SEEDS:
        return "collect"
    for name, seeds in SPLITS.items():
        if int(seed) in seeds:
            return name
    raise ValueError(f"seed {seed} lies in no seed range ({SEED_RANGES})")
