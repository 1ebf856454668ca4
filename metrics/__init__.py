"""Metrics, side by side: open-loop BEV IoU (:mod:`metrics.iou`), robustness over a corruption
suite (:mod:`metrics.robustness`), closed-loop driving aggregates (:mod:`metrics.driving`), paired cell comparisons and
episode-count power calculations (:mod:`metrics.power`) and the statistics behind their confidence
intervals (:mod:`metrics.stats`).

numpy / scipy only, and of the project only :mod:`bevcontract`: the jobs, the closed loop and
the reports all import the same definitions.
"""
