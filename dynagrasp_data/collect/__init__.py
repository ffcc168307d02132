"""DynaGrasp-1600 collection: scripted experts, teleop, LeRobot dataset recording.

``runner`` (the collection job, seed ranges, workers, resume), ``recorder`` (one crash-safe LeRobot dataset per
task, reading several as one), ``teleop`` (keyboard source), ``info`` (summary of a root), ``experts``.
"""
