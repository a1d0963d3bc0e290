"""Hazards `C(t)` of `P_a' = -C P_a` (paper, Eq. 1), one module per family.

- `_base.py`: the interface (`AbstractHazard`, `AbstractKinkedHazard`,
  `AbstractWallFluxHazard`, `HazardInputs`), the method registry and `hazard_rate`, the one
  place every engine evaluates a hazard;
- `_paper.py`: `"paper"` and `"rice"`, the truncated-Gaussian wall fluxes of Eq. (1);
- the clumping-aware hazards for lightly damped plants (ζ < 0.2; `docs/low_damping.md`):
  `_vanmarcke.py`, `_envelope.py`, `_lookback.py`, `_depletion.py` (with `"auto"`), their
  shared helpers in `_common.py`.

All are pure functions of `(HazardInputs, WallState)` and the plant constants returned by
`init(system)` (computed once per solve), so the joint and the batched solves use them
unchanged. No LAPACK custom call is compiled (see `fxjax._spectral.solve_small`).
"""

from ._base import (
    AbstractHazard as AbstractHazard,
    AbstractKinkedHazard as AbstractKinkedHazard,
    AbstractWallFluxHazard as AbstractWallFluxHazard,
    HazardInputs as HazardInputs,
    available_methods as available_methods,
    hazard_rate as hazard_rate,
    register_hazard as register_hazard,
    resolve_hazard as resolve_hazard,
)
from ._depletion import AutoHazard as AutoHazard, DepletionHazard as DepletionHazard
from ._envelope import EnvelopeHazard as EnvelopeHazard
from ._lookback import LookbackHazard as LookbackHazard
from ._paper import PaperHazard as PaperHazard, RiceHazard as RiceHazard
from ._vanmarcke import VanmarckeHazard as VanmarckeHazard

# The method names, in the order of `available_methods()`.
for _name, _factory in (
    ("paper", PaperHazard),
    ("rice", RiceHazard),
    ("vanmarcke", VanmarckeHazard),
    ("envelope", EnvelopeHazard),
    ("lookback", LookbackHazard),
    ("depletion", DepletionHazard),
    ("auto", AutoHazard),
):
    register_hazard(_name, _factory)
del _name, _factory
