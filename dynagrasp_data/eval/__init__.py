"""Closed-loop evaluation on DynaGrasp-32 and its reporting.

* :mod:`~dynagrasp_data.eval.loop`   one episode: observe, chunk, DynaWM regeneration, latency holds, execute, replan
* :mod:`~dynagrasp_data.eval.setting` one run's configuration and the plan every process shares; the record fields
* :mod:`~dynagrasp_data.eval.runner`  the jobs (arm, task, seed) and the runner that plays them in lockstep, in a pool
* :mod:`~dynagrasp_data.eval.results` the results directory: one setting, its records, machines, parts and summary
* :mod:`~dynagrasp_data.eval.job`     ``dynagrasp eval``: tasks x episodes over those, resumable, sharded under torchrun
* :mod:`~dynagrasp_data.eval.ledger`  the test ledger: the test split once per final setting
* :mod:`~dynagrasp_data.eval.report` ``dynagrasp report``: the paper's tables (Markdown + JSON) and plots

Nothing heavy is imported here: import the module you need.
"""
