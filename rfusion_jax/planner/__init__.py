"""The geometry planner: vantage points chosen by the range geometry they build (JAX).

:func:`planner_action` picks one env's next move on the action grid by the predicted 3D std
of the estimate after one or two more ranges plus λ · travel (``vantage``); :func:`valid_prob`
is its model of which views will read the tag.
"""

from rfusion_jax.planner.vantage import (
    EPS_H,
    MISS_M,
    P_MIN,
    compiler_options,
    planner_action,
    valid_prob,
)

__all__ = ["EPS_H", "MISS_M", "P_MIN", "compiler_options", "planner_action", "valid_prob"]
