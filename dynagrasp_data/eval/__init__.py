"""Closed-loop evaluation on DynaGrasp-32 and its reporting.

* :mod:`~dynagrasp_data.eval.loop`   one episode: observe, chunk, DynaWM regeneration, latency holds, execute, replan
* :mod:`~dynagrasp_data.eval.job`    ``dynagrasp eval``: tasks x episodes, spawned workers, resumable outputs, videos
* :mod:`~dynagrasp_data.eval.report` ``dynagrasp report``: the paper's tables (Markdown + JSON) and plots

Nothing heavy is imported here: import the module you need.
"""
