"""Design by the closed loop: the MPC's weights tuned on a batch of Monte Carlo closed loops.

The data flow: `parameters` (`LogWeights`: which diagonal weight entries of `Q`, `R`, `Q_N`
are tuned, as log-scales `theta`) and `objective` (`AbstractObjective`: a scalar of the
episodes' outputs and inputs; `ParkingObjective` for the tractor-trailer) -> `closed_loop`
(`ClosedLoopDesign`: the batched closed loop of `kbjax.montecarlo.batched` as a function of
`theta`; `evaluate` on an `EpisodeTable`, `value_and_gradient` its forward-mode derivative)
-> `tuner` (`tune`: optax on the training episodes, the objective before and after on training
and held-out episodes).

    design = ClosedLoopDesign.of(kbmpc(model, config), Track.of(reference, steps=100))
    train = draw_episodes(model.system, reference.x0, 16, seed=0)
    held_out = draw_episodes(model.system, reference.x0, 16, seed=1)
    result = tune(design, train, held_out, steps=5)   # result.config: the tuned MPCConfig
"""

from .closed_loop import DESIGN_QP_SETTINGS as DESIGN_QP_SETTINGS
from .closed_loop import ClosedLoopDesign as ClosedLoopDesign
from .closed_loop import Evaluation as Evaluation
from .closed_loop import evaluate as evaluate
from .closed_loop import value_and_gradient as value_and_gradient
from .objective import AbstractObjective as AbstractObjective
from .objective import ParkingObjective as ParkingObjective
from .parameters import TUNABLE as TUNABLE
from .parameters import LogWeights as LogWeights
from .tuner import TuneResult as TuneResult
from .tuner import tune as tune

__all__ = ["DESIGN_QP_SETTINGS", "TUNABLE", "AbstractObjective", "ClosedLoopDesign", "Evaluation", "LogWeights",
           "ParkingObjective", "TuneResult", "evaluate", "tune", "value_and_gradient"]
