"""The loss weights of the BEVCar recipes (torch-free, so a job's --help can show them).

``bevcar.network.losses`` uses them; ``python -m bevcar.train`` names them in its options.
"""

from __future__ import annotations

POS_WEIGHT = 2.13
FOCAL_ALPHA = 0.25
FOCAL_GAMMA = 3.0
#: Per-class focal alpha of the simulator recipe (MAP_CLASSES order): 0.5 for the drivable area
#: (with gamma 1, SIM_MAP_GAMMA; v3 used the official 0.25), 0.6 for the six thin classes. Why (benchmarks/thin_classes.py): with gamma 3 the
#: focal loss is so flat that its minimiser for a cell that is positive with probability q is
#: p* = 0.42 at q = 0.5 under alpha 0.25; an under-trained network is never that sure of a
#: 1-2 cell wide class, so its class cells sat at mean p 0.1-0.27 (< the 0.4 threshold, IoU 0)
#: while being 2x higher than elsewhere. alpha 0.6 moves p* = 0.4 down to q ~ 0.15.
SIM_MAP_ALPHA: tuple[float, ...] = (0.5, 0.6, 0.6, 0.6, 0.6, 0.6, 0.6)
#: Per-class focal gamma of the simulator recipe: 1 for the drivable area, the official 3 for the
#: thin classes. Why (v3 fine-tune, held-out SUMO networks): under gamma 3 a negative cell at
#: p = 0.35 costs 0.75 * 0.35**3 * ln(1/0.65) = 0.007, so the drivable head kept a grey haze of
#: p 0.3-0.45 over grass, which the 0.4 threshold turns into false positives (0-10 m: 63 % of the
#: cells predicted against 33 % true, IoU 52). Gamma 1 with alpha 0.5 costs that cell 0.075
#: (10x) and has its minimiser at p = 0.5 for a cell positive half the time, near the threshold.
SIM_MAP_GAMMA: tuple[float, ...] = (1.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0)
