"""Tuning the rules by gradient: :func:`tune` finds the :class:`~anticipax.RuleParams` that
minimise an :class:`~anticipax.objectives.Objective`, averaged over a batch of threats.

The response (:func:`anticipax.respond`) is one differentiable function of its parameters, so
the loss over ``N`` threats and its gradient come from one compiled program (``vmap`` over the
threats, ``value_and_grad`` over the parameters; the balance solves differentiate implicitly).
The search is optax's Adam (or any optax optimiser given), in relative coordinates (every free
field moves in units of its starting value, so degrees, metres and gains step alike), projected
onto each field's bounds after every step.

The program takes every parameter and a mask of the free ones, the threats and the objective's
weights as arguments: tuning other fields, other threats of the same number, or another objective
runs the same compiled program.
"""

from .loop import TuneResult, tune
from .program import DEFAULT_FREE, PARAM_NAMES, as_program_input, batch_loss, default_bounds

__all__ = ["tune", "TuneResult", "batch_loss", "default_bounds", "DEFAULT_FREE",
           "PARAM_NAMES", "as_program_input"]
