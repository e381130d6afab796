"""controller.jit.loop_safe: compiled without numba's runtime, so a loop-safe function cannot
allocate, and its array arguments carry no reference counting per call."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit
from numba.core.errors import TypingError

from controller.command import command_value
from controller.jit import loop_safe
from controller.kernel import kernel_hold, kernel_step
from plant_sim.augmented import advance, schedule
from plant_sim.effects import actuate, draw_lost, sense
from plant_sim.exact import plant_step
from study.metrics import acc_sample, lyapunov_value


def _allocates(n):
    return np.zeros(n).sum()


def _accumulate(a, b):
    s = 0.0
    for i in range(a.shape[0]):
        a[i] += b[i]
        s += a[i]
    return s


def test_a_loop_safe_function_that_allocates_does_not_compile():
    f = loop_safe(_allocates)
    with pytest.raises(TypingError):
        f(3)
    assert njit(_allocates)(3) == 0.0  # the same function with the runtime compiles


def test_a_loop_safe_function_works_on_arrays_from_python_and_from_compiled_callers():
    f = loop_safe(_accumulate)

    @njit
    def caller(a, b, n):
        t = 0.0
        for _ in range(n):
            t += f(a, b)
        return t

    a, b = np.zeros(3), np.arange(3.0)
    assert f(a, b) == 3.0
    assert a.tolist() == [0.0, 1.0, 2.0]
    assert caller(a, b, 2) == 6.0 + 9.0
    assert a.tolist() == [0.0, 3.0, 6.0]


@pytest.mark.parametrize("fn", [kernel_step, kernel_hold, command_value, plant_step, schedule, advance, actuate,
                                sense, draw_lost, lyapunov_value, acc_sample])
def test_the_per_sample_functions_are_compiled_loop_safe(fn):
    # what the lanes, the plant simulator and the controller call every sample
    assert fn.targetoptions.get("_nrt") is False
