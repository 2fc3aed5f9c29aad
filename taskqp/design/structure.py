"""Task-based optimisation of a manipulator's structure (the seed's P-I and P-II).

Given a DH robot, the structure parameters left free (with bounds) and a
drilling pattern, find the structure and one joint configuration per hole
that reach every hole within the joint limits. One bounded nonlinear least
squares problem over all unknowns at once:

    x = [p (structure, n_p); q_1; ...; q_H (one configuration per hole)]

This module is the public face of :mod:`taskqp.design`; the pieces live in

- :mod:`taskqp.design.parameters` — the free parameters, their names and
  bounds, the objective weights, the DH table they edit;
- :mod:`taskqp.design.problem` — the residuals and their analytic, sparse
  Jacobians (:class:`DesignProblem`);
- :mod:`taskqp.design.solve` — the solver (bounded trust region), the
  bounded inverse kinematics of every hole and :func:`optimize_structure`;
- :mod:`taskqp.design.report` — per-hole reports, the before/after result,
  the optimised table as a robots/-format file (:func:`write_dh_table`);
- :mod:`taskqp.design.plot` — :func:`plot_design`;
- :mod:`taskqp.design.command` — :func:`design_main`, the ``taskqp design``
  command.
"""

from __future__ import annotations

import sys

from taskqp.design.command import design_main
from taskqp.design.parameters import (
    FreeParameter,
    Weights,
    free_parameters,
    load_table,
    structure_parameters,
)
from taskqp.design.plot import plot_design
from taskqp.design.problem import DesignProblem
from taskqp.design.report import DesignResult, HoleReport, dh_table_text, write_dh_table
from taskqp.design.solve import optimize_structure, solve_configurations

__all__ = [
    "DesignProblem",
    "DesignResult",
    "FreeParameter",
    "HoleReport",
    "Weights",
    "design_main",
    "dh_table_text",
    "free_parameters",
    "load_table",
    "optimize_structure",
    "plot_design",
    "solve_configurations",
    "structure_parameters",
    "write_dh_table",
]

if __name__ == "__main__":
    sys.exit(design_main())
