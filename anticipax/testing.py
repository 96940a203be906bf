"""Assertions for your own test suites: is a motion balanced, are its feet planted, does it stay
inside the joint limits, is it smooth, are gradients finite. Each fails with a message that says
which frame, which joint or foot, and by how much (see :mod:`anticipax._src.testing`)."""

from ._src.testing import (assert_balanced, assert_feet_planted, assert_finite_gradients, assert_smooth,
                           assert_within_limits)

__all__ = ["assert_balanced", "assert_feet_planted", "assert_within_limits", "assert_smooth",
           "assert_finite_gradients"]
