"""How close taskqp's QP cycle is to the least Python the same cycle can be (issue 15).

The Panda cycle of ``taskqp bench`` (pose P-control with the quaternion error
of Eq. 3.9, kv = kw = 10 1/s; posture objective, weight 1e-4; joint-limit box;
damping λ = 0.01, so H = JᵀJ + w I + λ² I) written out by hand: one
``computeJointJacobians``, the frame's placement and Jacobian, the stacked
system [J ẋ; √w I √w ẋ_p; λ I 0] in a kept buffer, one product BᵀB, one
Cholesky solve, the box checked on floats, ``pin.integrate``. No task objects,
no terms, no solver plan, no checks of the user's input — what a framework adds
over this is its own bookkeeping.

It first checks that the hand-written cycle computes taskqp's q̇ (to 1e-9 at
every configuration of a taskqp run, where no joint limit binds), then times
both closed loops (and pink's, when installed) in turns, min over repeats of
the per-cycle mean (robust on a loaded machine), garbage collector off.

Usage: ``python comparisons/python_floor.py [--cycles 200] [--repeats 10]``.
"""

from __future__ import annotations

import argparse
import gc
import math
import timeit
from collections.abc import Callable

import numpy as np
import pinocchio as pin
from scipy.linalg import lapack

import taskqp
from taskqp.eval import bench_qp

KV = 10.0
POSTURE_WEIGHT = 1e-4
DAMPING = 0.01
DT = 0.01


def taskqp_cycle(robot: taskqp.Robot) -> tuple[Callable[[], None], taskqp.Controller, dict]:
    q = robot.neutral()
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    pose = taskqp.PoseTask("panda_hand", p0, quat0, kv=KV, kw=KV)
    ctrl = taskqp.Controller(robot, [pose, taskqp.PostureTask(q.copy(), gain=1.0,
                                                              weight=POSTURE_WEIGHT),
                                     taskqp.JointLimits()],
                             solver="qp", damping=DAMPING, dt=DT)
    state = {"q": q, "k": 0, "p0": p0, "pose": pose}

    def cycle() -> None:
        k = state["k"]
        t = k * DT
        pose.set_target(bench_qp.target(p0, t))
        qdot = ctrl.step(state["q"], t)
        state["q"] = robot.integrate(state["q"], qdot, DT)
        state["k"] = (k + 1) % 200

    return cycle, ctrl, state


class HandCycle:
    """The same cycle by hand (module docstring)."""

    def __init__(self, robot: taskqp.Robot) -> None:
        model = robot.model
        self.model, self.data = model, model.createData()
        self.fid = model.getFrameId("panda_hand")
        n = model.nv
        q0 = robot.neutral()
        pin.computeJointJacobians(self.model, self.data, q0)
        M = pin.updateFramePlacement(self.model, self.data, self.fid)
        x, y, z, qx, qy, qz, qw = pin.SE3ToXYZQUAT(M).tolist()
        sign = 1.0 if qw >= 0 else -1.0
        self.p0 = np.array([x, y, z])
        self.quat_d = [sign * qw, sign * qx, sign * qy, sign * qz]  # w, x, y, z
        self.q_post = q0.copy()
        self.sw = math.sqrt(POSTURE_WEIGHT)
        self.B = np.zeros((6 + 2 * n, n + 1))  # [J ẋ; √w I √w ẋ_p; λ I 0]
        self.B[6:6 + n, :n] = self.sw * np.eye(n)
        self.B[6 + n:, :n] = DAMPING * np.eye(n)
        self.BtB = np.empty((n + 1, n + 1))
        self.lo_q, self.hi_q = model.lowerPositionLimit.copy(), model.upperPositionLimit.copy()
        self.vmax = model.velocityLimit.copy()
        self.n = n
        self.q = q0.copy()
        self.k = 0

    def qdot(self, q: np.ndarray, target: np.ndarray) -> np.ndarray:
        model, data, fid, n, B = self.model, self.data, self.fid, self.n, self.B
        pin.computeJointJacobians(model, data, q)
        x, y, z, qx, qy, qz, qw = pin.SE3ToXYZQUAT(pin.updateFramePlacement(model, data,
                                                                            fid)).tolist()
        if qw < 0.0:
            qx, qy, qz, qw = -qx, -qy, -qz, -qw
        dw, dx, dy, dz = self.quat_d
        # Eq. 3.9: e_O = w q_d_v − w_d q_v − q_d_v × q_v, on the shortest arc
        if dw * qw + dx * qx + dy * qy + dz * qz < 0.0:
            dw, dx, dy, dz = -dw, -dx, -dy, -dz
        ex = qw * dx - dw * qx - (dy * qz - dz * qy)
        ey = qw * dy - dw * qy - (dz * qx - dx * qz)
        ez = qw * dz - dw * qz - (dx * qy - dy * qx)
        xd, yd, zd = target.tolist()
        B[:6, :n] = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        B[:6, n] = (KV * (xd - x), KV * (yd - y), KV * (zd - z), KV * ex, KV * ey, KV * ez)
        B[6:6 + n, n] = self.sw * (self.q_post - q)
        M = np.matmul(B.T, B, out=self.BtB)
        _, sol, info = lapack.dposv(M[:n, :n], M[:n, n])
        lo = np.maximum((self.lo_q - q) * (1.0 / DT), -self.vmax)
        hi = np.minimum((self.hi_q - q) * (1.0 / DT), self.vmax)
        s = sol.tolist()
        if info or not (all(map(float.__le__, lo.tolist(), s))
                        and all(map(float.__le__, s, hi.tolist()))):
            raise RuntimeError("the box binds: the hand cycle covers the unconstrained case")
        return sol

    def cycle(self) -> None:
        k = self.k
        qdot = self.qdot(self.q, bench_qp.target(self.p0, k * DT))
        self.q = pin.integrate(self.model, self.q, qdot * DT)
        self.k = (k + 1) % 200


def check_same_qdot(robot: taskqp.Robot, cycles: int) -> float:
    """Largest |q̇_hand − q̇_taskqp| over a taskqp run's configurations."""
    cycle, ctrl, state = taskqp_cycle(robot)
    hand = HandCycle(robot)
    worst = 0.0
    for _ in range(cycles):
        k, q = state["k"], state["q"].copy()
        cycle()
        want = ctrl.last_result.qdot if ctrl.last_result is not None else None
        assert want is not None
        got = hand.qdot(q, bench_qp.target(state["p0"], k * DT))
        worst = max(worst, float(np.abs(got - want).max()))
    return worst


def pink_cycle(robot: taskqp.Robot) -> Callable[[], None] | None:
    try:
        import pink
        from pink.limits import ConfigurationLimit, VelocityLimit
        from pink.tasks import FrameTask, PostureTask
    except ImportError:
        return None
    model = robot.model
    q0 = robot.neutral()
    conf = pink.Configuration(model, model.createData(), q0)
    frame = FrameTask("panda_hand", position_cost=1.0, orientation_cost=1.0, gain=1.0)
    T0 = conf.get_transform_frame_to_world("panda_hand").copy()
    frame.set_target(T0)
    posture = PostureTask(cost=1e-2)
    posture.set_target(q0)
    limits = [ConfigurationLimit(model), VelocityLimit(model)]
    p0 = T0.translation.copy()
    state = {"q": q0, "k": 0}

    def cycle() -> None:
        k = state["k"]
        T = T0.copy()
        T.translation = bench_qp.target(p0, k * DT)
        frame.set_target(T)
        conf.update(state["q"])
        v = pink.solve_ik(conf, [frame, posture], DT, solver="daqp", limits=limits,
                          damping=1e-4)
        state["q"] = pin.integrate(model, state["q"], v * DT)
        state["k"] = (k + 1) % 200

    return cycle


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=200, help="cycles per timed batch")
    ap.add_argument("--repeats", type=int, default=10, help="rounds (the best kept)")
    args = ap.parse_args()
    robot = taskqp.load_robot("panda")
    worst = check_same_qdot(robot, 600)
    print(f"hand cycle vs taskqp: max |Δq̇| = {worst:.2e} over 600 cycles")
    if worst > 1e-9:
        raise SystemExit("the hand cycle does not compute taskqp's q̇: no comparison")
    loops: dict[str, Callable[[], None]] = {"taskqp QP": taskqp_cycle(robot)[0],
                                            "hand-written": HandCycle(robot).cycle}
    pink = pink_cycle(robot)
    if pink is not None:
        loops["pink/daqp"] = pink
    for f in loops.values():  # warm up
        for _ in range(300):
            f()
    best = dict.fromkeys(loops, math.inf)
    gc.disable()
    try:
        for _ in range(args.repeats):
            for name, f in loops.items():
                t = min(timeit.repeat(f, number=args.cycles, repeat=3)) / args.cycles
                best[name] = min(best[name], t * 1e6)
    finally:
        gc.enable()
    base = best.get("pink/daqp")
    for name, us in best.items():
        ratio = f"  × pink {us / base:.2f}" if base else ""
        print(f"{name:<14}{us:8.1f} µs{ratio}")


if __name__ == "__main__":
    main()
