"""Metrics, side by side: open-loop BEV IoU (:mod:`metrics.iou`), robustness over a corruption
suite (:mod:`metrics.robustness`), closed-loop driving aggregates (:mod:`metrics.driving`) and the
statistics behind their confidence intervals (:mod:`metrics.stats`).

numpy / scipy only, and of the project only :mod:`bevcar.contract`: the jobs, the closed loop and
the reports all import the same definitions.
"""
