"""The numeric core: numpy only, no gymnasium or pettingzoo.

Geometry (errors, gradients, rigidity matrix), rigidity tests, the formation
library, the event functions and the exact event-driven simulators (single and
double integrator). Everything
the environments, baselines and evaluation compute about the formation comes
from here.
"""

from .events import (  # noqa: F401  (re-exported)
    PAPER_PARAMETERS,
    TRIGGER_NAMES,
    EventRule,
    PeriodicRule,
    centralized,
    distributed,
    make_trigger,
    modified,
    periodic,
    threshold,
)
from .features import FEATURE_HIGH, FEATURE_LOW, FEATURE_RANGES, INVARIANT_FEATURES, invariant_features  # noqa: F401
from .formation import Formation, check_positions  # noqa: F401
from .geometry import (  # noqa: F401  (re-exported)
    Graph,
    align_shape,
    distance_errors,
    edge_vectors,
    gradient_from_edge_errors,
    gradient_from_errors,
    gradient_from_offsets,
    local_gradients,
    neighbour_offsets,
    normalized_errors,
    potential,
    random_rotations,
    rigidity_matrix,
)
from .library import FORMATION_NAMES, make_formation, resolve_formation  # noqa: F401
from .rigidity import (  # noqa: F401  (re-exported)
    is_connected,
    is_generically_rigid,
    is_infinitesimally_rigid,
    is_minimally_rigid_count,
    pebble_game_independent_edges,
    rigid_rank,
    rigidity_rank,
)
from .simulator import DoubleSimulationResult, SimulationResult, ZenoError, simulate, simulate_double  # noqa: F401  # noqa: F401
