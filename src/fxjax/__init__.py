"""fxjax: first-excursion probabilities of stochastic linear systems in JAX.

Implements Greytak & Hover (2011), "A Single Differential Equation for First-Excursion Time
in a Class of Linear Systems": the covariance Riccati equation and the survival ODE of its
Eq. (1) as one jit-compiled, differentiable, batchable diffrax solve.
"""

import importlib.metadata

from . import examples as examples, planar as planar
from ._batch import (
    CorridorFunction as CorridorFunction,
    first_excursion_batch as first_excursion_batch,
)
from ._corridor import Corridor as Corridor, WallState as WallState
from ._cost import risk_cost as risk_cost
from ._first_excursion import first_excursion as first_excursion
from ._hazards import (
    AbstractHazard as AbstractHazard,
    AbstractKinkedHazard as AbstractKinkedHazard,
    AbstractWallFluxHazard as AbstractWallFluxHazard,
    AutoHazard as AutoHazard,
    DepletionHazard as DepletionHazard,
    EnvelopeHazard as EnvelopeHazard,
    HazardInputs as HazardInputs,
    LookbackHazard as LookbackHazard,
    PaperHazard as PaperHazard,
    RiceHazard as RiceHazard,
    VanmarckeHazard as VanmarckeHazard,
    available_methods as available_methods,
    register_hazard as register_hazard,
)
from ._importance import (
    ImportanceSamplingSolution as ImportanceSamplingSolution,
    importance_sampling as importance_sampling,
)
from ._montecarlo import MonteCarloSolution as MonteCarloSolution, monte_carlo as monte_carlo
from ._plotting import plot_first_excursion as plot_first_excursion
from ._region import (
    AbstractRegion as AbstractRegion,
    ConvexPolygon as ConvexPolygon,
    PiecewiseRegion as PiecewiseRegion,
)
from ._region_hazard import RegionHazard as RegionHazard
from ._solution import RESULTS as RESULTS, FirstExcursionSolution as FirstExcursionSolution
from ._spectral import (
    SpectralMoments as SpectralMoments,
    spectral_moments as spectral_moments,
    stationary_covariance as stationary_covariance,
)
from ._system import (
    AbstractTimeFunction as AbstractTimeFunction,
    Constant as Constant,
    FunctionOfTime as FunctionOfTime,
    LinearSystem as LinearSystem,
)
from ._walls import (
    AbstractSmoothWall as AbstractSmoothWall,
    AbstractWall as AbstractWall,
    ConstantWall as ConstantWall,
    FunctionWall as FunctionWall,
    InterpolatedWall as InterpolatedWall,
    PiecewiseWall as PiecewiseWall,
    SinusoidWall as SinusoidWall,
)

try:
    __version__ = importlib.metadata.version("fxjax")
except importlib.metadata.PackageNotFoundError:  # pragma: no cover
    __version__ = "0.0.0"
