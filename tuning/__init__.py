"""Controller tuning for IPMC devices: classical and algorithmic Iterative Feedback Tuning.

Controllers (`PI`, `PID`, `PID2DOF`, `LinearController`), plants behind one
experiment interface (`DiscretePlant`, `IPMCPlant`), the IFT criterion and
`IFTTuner` with the experiment-based ("classical"), CasADi ("algorithmic")
and "hybrid" gradient routes, and the cross-check between them
(`tuning.crosscheck.run_crosscheck`); the drying, noisy `VirtualRig`, online
IFT on periodic references (`OnlineIFT`), gain schedules fitted with cvxpy
(`fit_gain_schedule`) and the book's device cases (`tuning.cases.run_case`).
"""

from .controllers import PI, PID, PID2DOF, Controller, LinearController
from .criterion import CriterionSettings, criterion, criterion_gradient
from .closed_loop import ClosedLoop, closed_loop
from .ift import IFTTuner, IterationRecord, constrained_step, ift_gradient, ift_sensitivities
from .plants import DiscretePlant, ExperimentData, IPMCPlant
from .rig import VirtualRig
from .online import OnlineIFT
from .schedule import GainSchedule, fit_gain_schedule

__all__ = [
    "Controller", "PI", "PID", "PID2DOF", "LinearController",
    "DiscretePlant", "IPMCPlant", "ExperimentData",
    "criterion", "criterion_gradient", "CriterionSettings",
    "ClosedLoop", "closed_loop",
    "IFTTuner", "IterationRecord", "ift_gradient", "ift_sensitivities", "constrained_step",
    "VirtualRig", "OnlineIFT", "GainSchedule", "fit_gain_schedule",
]
