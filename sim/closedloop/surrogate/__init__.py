"""A perception error model (PEM) on GT BEV rasters, fitted to IoU tables (docs/perception.md).

Why: closed-loop studies need thousands of perception calls; the network runs at a few Hz on
CPU. The surrogate perturbs the GT the way a BEV segmentation network errs, with parameters
fitted so that its IoU on simulated frames matches a target table: the BEVCar paper's
(``paper:*`` profiles) or a real network's robustness records (``measured:*``).

* :mod:`.model`: the error model and :data:`FIXED_ASSUMPTIONS` (every hand-set parameter);
* :mod:`.profiles`: the paper targets, profile files and the one name resolver;
* :mod:`.fit`: frame sets, the deterministic fit and the validation rows;
* :mod:`.cli`: ``python -m sim.closedloop.surrogate fit | list | validate``.
"""

from sim.closedloop.surrogate.model import FIXED_ASSUMPTIONS, RING_NAMES, SurrogatePEM, fixed_params
from sim.closedloop.surrogate.profiles import (
    ALIASES,
    PAPER_PROFILES,
    PAPER_TARGETS,
    all_profiles,
    known_profiles,
    load_params,
    params_of,
    resolve_profile,
)

__all__ = [
    "ALIASES",
    "FIXED_ASSUMPTIONS",
    "PAPER_PROFILES",
    "PAPER_TARGETS",
    "RING_NAMES",
    "SurrogatePEM",
    "all_profiles",
    "fixed_params",
    "known_profiles",
    "load_params",
    "params_of",
    "resolve_profile",
]
