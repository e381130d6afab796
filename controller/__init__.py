"""The direct self-tuning regulator: design, pure kernels, and the controller service.

This package never imports :mod:`plant_sim` and never sees a0, a1 or |b|.
"""

from controller.command import Command, command_value
from controller.design import DesignError, STRDesign, reference_model
from controller.kernel import DirectSTR, build_coefficients, controller_rhs, kernel_step
from controller.zoh import zoh, zoh_delayed

__all__ = [
    "Command",
    "command_value",
    "DesignError",
    "STRDesign",
    "reference_model",
    "DirectSTR",
    "build_coefficients",
    "controller_rhs",
    "kernel_step",
    "zoh",
    "zoh_delayed",
]
