"""The solver variants of the comparison (:data:`SOLVERS`; see :mod:`taskqp.eval.compare`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from taskqp.controller import Controller
from taskqp.errors import InputError, NotApplicableError, PeerUnsupportedError
from taskqp.eval.mink_adapter import MinkController
from taskqp.eval.peer_common import PeerController, flatten_weights
from taskqp.eval.pink_adapter import PinkController
from taskqp.sim.scenario import Scenario
from taskqp.tasks.avoidance_points import AvoidancePointsTask
from taskqp.tasks.base import Task

__all__ = [
    "DEFAULT_SOLVERS",
    "PRIORITY_WEIGHT",
    "SOLVERS",
    "AnyController",
    "SolverSpec",
    "avoidance_tasks",
    "make_controller",
    "solver_spec",
]

PRIORITY_WEIGHT = 1e-4  #: weight factor per priority level for the weighted variants

#: What a variant builds: taskqp's controller or a peer adapter (both drive ``simulate``).
AnyController = Controller | PeerController


def avoidance_tasks(scen: Scenario) -> list[AvoidancePointsTask]:
    """The scenario's avoidance tasks (obstacles and self-collision alike)."""
    return [t for t in scen.tasks if isinstance(t, AvoidancePointsTask)]


def _set_hard(scen: Scenario, hard: bool) -> None:
    for t in avoidance_tasks(scen):
        t.hard = hard


def _flatten(scen: Scenario, priority_weight: float) -> None:
    weights = flatten_weights(scen.tasks, priority_weight)
    for t in scen.tasks:
        if isinstance(t, Task) and id(t) in weights:
            t.weight = weights[id(t)]
            t.priority = 0


def _build_reference(scen: Scenario, law: str) -> Controller:
    _set_hard(scen, False)
    return scen.controller("reference", law=law)


def _build_qp(scen: Scenario, mode: str, priority_weight: float) -> Controller:
    if mode == "hard":
        if not avoidance_tasks(scen):
            raise NotApplicableError("no obstacle avoidance task (same as qp-strict)")
        _set_hard(scen, True)
    else:
        _set_hard(scen, False)
    if mode == "weighted":
        _flatten(scen, priority_weight)
    return scen.controller("qp")


def _build_peer(scen: Scenario, peer: str, backend: str, priority_weight: float
                ) -> PeerController:
    cls = PinkController if peer == "pink" else MinkController
    try:
        return cls(scen, solver=backend, priority_weight=priority_weight)
    except PeerUnsupportedError as exc:
        raise NotApplicableError(str(exc)) from None


@dataclass(frozen=True)
class SolverSpec:
    """A named solver variant: ``build(scenario, priority_weight) -> controller``."""

    name: str
    description: str
    build: Callable[[Scenario, float], AnyController]
    peer: str | None = None


SOLVERS: dict[str, SolverSpec] = {
    "reference": SolverSpec("reference", "Eq. 3.18 (closed form, damped)",
                            lambda s, pw: _build_reference(s, "eq318")),
    "reference-tp": SolverSpec("reference-tp", "classical task-priority form (closed form)",
                               lambda s, pw: _build_reference(s, "task_priority")),
    "qp-weighted": SolverSpec("qp-weighted", "QP, one level, priorities as weights",
                              lambda s, pw: _build_qp(s, "weighted", pw)),
    "qp-strict": SolverSpec("qp-strict", "QP, strict priorities (cascade)",
                            lambda s, pw: _build_qp(s, "strict", pw)),
    "qp-hard": SolverSpec("qp-hard", "QP, strict priorities, hard obstacle constraints",
                          lambda s, pw: _build_qp(s, "hard", pw)),
    "pink": SolverSpec("pink", "pink.solve_ik (daqp), SelfCollisionBarrier",
                       lambda s, pw: _build_peer(s, "pink", "daqp", pw), peer="pink"),
    "mink": SolverSpec("mink", "mink.solve_ik (daqp), CollisionAvoidanceLimit",
                       lambda s, pw: _build_peer(s, "mink", "daqp", pw), peer="mink"),
}

DEFAULT_SOLVERS = tuple(SOLVERS)


def solver_spec(name: str) -> SolverSpec:
    """The spec of ``name``; ``pink:<backend>`` / ``mink:<backend>`` pick the QP back-end."""
    if name in SOLVERS:
        return SOLVERS[name]
    peer, _, backend = name.partition(":")
    if peer in ("pink", "mink") and backend:
        return SolverSpec(name, f"{peer}.solve_ik ({backend})",
                          lambda s, pw: _build_peer(s, peer, backend, pw), peer=peer)
    raise InputError(f"solver {name!r}: expected one of {', '.join(SOLVERS)} "
                     "(or pink:<qp backend>, mink:<qp backend>)")


def make_controller(name: str, scenario: Scenario, *,
                    priority_weight: float = PRIORITY_WEIGHT) -> AnyController:
    """The controller of solver variant ``name`` for ``scenario`` (mutates its tasks).

    Raises :class:`NotApplicableError` or :class:`taskqp.eval.peers.PeerUnavailableError`.
    """
    return solver_spec(name).build(scenario, priority_weight)
