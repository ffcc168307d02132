"""The stores the jobs hand on to each other: the chunk store (``chunks``), the frame cache (``frames``) and the
target-state labels (``targets``); each module owns its schema, opening, checks and the job that fills it."""
