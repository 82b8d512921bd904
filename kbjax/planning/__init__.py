"""Reference trajectories for the tracking controllers (the paper's section V-B).

The paper tracks a perpendicular-parking trajectory from an optimization-based planner
discretized at about 0.5 s and resampled to 0.05 s, so that the reference does not satisfy the
dynamics at the controllers' step. `plan` builds such references: multiple shooting of the
nominal tractor-trailer with RK4 at `dt_plan = 0.5 s` (`shooting`), footprint-versus-wall
collision constraints (`geometry`), limits with a margin, solved by an augmented Lagrangian
with L-BFGS (`augmented_lagrangian`), then linearly interpolated to 0.05 s (`reference`).
"""

from .geometry import Footprint as Footprint
from .planner import get_scenario as get_scenario
from .planner import plan as plan
from .reference import REPORT_KEYS as REPORT_KEYS
from .reference import Reference as Reference
from .reference import dynamic_defect as dynamic_defect
from .reference import load_reference as load_reference
from .reference import resample as resample
from .reference import save_reference as save_reference
from .scenarios import SCENARIOS as SCENARIOS
from .scenarios import Scenario as Scenario

__all__ = ["REPORT_KEYS", "SCENARIOS", "dynamic_defect", "Footprint", "get_scenario", "load_reference", "plan",
           "Reference", "resample", "save_reference", "Scenario"]
