"""The exact reference: the same weight QP solved by Clarabel on the host (float64).

Pad projection and the grasp matrix come from the same JAX stages as `grasp_quality`; only step 6
differs. Clarabel solves the elastic problem of `qp` exactly, lifted so that it stays sparse:

    variables (w ∈ R^{n_c}, y ∈ R⁴, t ∈ R⁴)   (n_c: triangles in contact)
    min ½‖y − Λ̂‖² + κ cᵀt   s.t.  y = Ĝ w,  Σ w = n_c,  1 − σ_W ≤ w ≤ 1 + σ_W,
                                 l − t ≤ y ≤ u + t,  t ≥ 0,

and, for the `feasible` flag, the paper's hard problem (t ≡ 0): feasible iff Clarabel does not find
it primal infeasible. This is the slow path (tens of ms per grasp) and the test oracle.
"""

from __future__ import annotations

import functools
import math

import clarabel
import jax
import numpy as np
from scipy import sparse

from vacgrasp_jax.sim.budget import measured
from vacgrasp_jax.sim.pad import sealed_radius
from vacgrasp_jax.sim.projection import project_pads
from vacgrasp_jax.sim.qp import IDEAL_WRENCH, violation_weights, wrench_limits
from vacgrasp_jax.sim.quality import _as_batch, map_chunks, with_fallback
from vacgrasp_jax.sim.wrench import grasp_matrix
from vacgrasp_jax.types import GraspResult, Gripper, Mesh, Settings


@functools.partial(jax.jit, static_argnames=("gripper", "settings", "fallback"))
def _stages(mesh, centers, approaches, rolls, gripper, settings, fallback):
    def chunk(grasps):
        pads = project_pads(mesh, *grasps, gripper, settings, fallback)
        matrices = jax.vmap(lambda pad: grasp_matrix(pad, gripper))(pads)
        sealed = jax.vmap(lambda c: sealed_radius(c, gripper))(pads.vertex_contact)
        return matrices, sealed, pads.overflow

    return map_chunks(chunk, (centers, approaches, rolls), settings.batch_size)


def _solve(P, q, A, b, cones):
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = 1e-10
    settings.tol_feas = 1e-10
    solver = clarabel.DefaultSolver(P, q, A, b, cones, settings)
    return solver.solve()


def solve_weights_reference(
    matrix: np.ndarray, contact: np.ndarray, pressure: float, gripper: Gripper = Gripper()
) -> dict:
    """Clarabel solution of one grasp's QP: weights (n,), wrench (4,), value, violation, feasible."""
    matrix = np.asarray(matrix, np.float64)
    contact = np.asarray(contact, bool)
    n = matrix.shape[1]
    g = matrix[:, contact]
    n_c = g.shape[1]
    lower, upper = (np.asarray(x, np.float64) for x in wrench_limits(float(pressure), gripper))
    c = np.asarray(violation_weights(gripper), np.float64)
    target = np.asarray(IDEAL_WRENCH)
    sigma = gripper.weight_spread

    def build(elastic: bool):
        n_t = 4 if elastic else 0
        n_var = n_c + 4 + n_t
        P = sparse.csc_matrix(
            (np.ones(4), (np.arange(n_c, n_c + 4), np.arange(n_c, n_c + 4))), shape=(n_var, n_var)
        )
        q = np.concatenate(
            [np.zeros(n_c), -target, gripper.infeasible_penalty * c if elastic else []]
        )
        I4, Iw = sparse.identity(4), sparse.identity(n_c)
        Zw4, Z4w = sparse.csc_matrix((n_c, 4)), sparse.csc_matrix((4, n_c))
        blocks = [
            [-sparse.csc_matrix(g), I4]
            + ([sparse.csc_matrix((4, 4))] if elastic else []),  # y = Ĝw
            [sparse.csc_matrix(np.ones((1, n_c))), sparse.csc_matrix((1, 4))]
            + ([sparse.csc_matrix((1, 4))] if elastic else []),
            [Iw, Zw4] + ([sparse.csc_matrix((n_c, 4))] if elastic else []),
            [-Iw, Zw4] + ([sparse.csc_matrix((n_c, 4))] if elastic else []),
            [Z4w, I4] + ([-I4] if elastic else []),
            [Z4w, -I4] + ([-I4] if elastic else []),
        ]
        b = [np.zeros(4), [n_c], np.full(n_c, 1 + sigma), np.full(n_c, -(1 - sigma)), upper, -lower]
        if elastic:
            blocks.append([sparse.csc_matrix((4, n_c)), sparse.csc_matrix((4, 4)), -I4])
            b.append(np.zeros(4))
        A = sparse.bmat(blocks, format="csc")
        cones = [clarabel.ZeroConeT(5), clarabel.NonnegativeConeT(A.shape[0] - 5)]
        return P, q, A, np.concatenate(b), cones

    sol = _solve(*build(elastic=True))
    if sol.status not in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
        raise RuntimeError(f"Clarabel failed on the elastic QP: {sol.status}")
    x = np.asarray(sol.x)
    y = g @ x[:n_c] if n_c else np.zeros(4)
    gap = np.maximum(lower - y, 0) + np.maximum(y - upper, 0)
    value = 0.5 * np.sum((y - target) ** 2) + gripper.infeasible_penalty * c @ gap
    hard = _solve(*build(elastic=False))
    feasible = hard.status in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)
    weights = np.ones(n)
    weights[contact] = x[:n_c]
    return dict(
        weights=weights, wrench=y, value=value, violation=float(np.max(c * gap)), feasible=feasible
    )


def grasp_quality_reference(
    mesh: Mesh,
    center,
    approach,
    gripper: Gripper = Gripper(),
    *,
    roll=0.0,
    settings: Settings = Settings(),
) -> GraspResult:
    """`grasp_quality` with the QP solved exactly by Clarabel (NumPy result, not differentiable)."""
    mesh = measured(mesh)
    batched, center, approach, roll = _as_batch(center, approach, roll)
    if not batched:
        center, approach, roll = center[None], approach[None], roll[None]

    def kernel(mesh, centers, approaches, rolls, settings, fallback):
        return _stages(mesh, centers, approaches, rolls, gripper, settings, fallback)

    stages = with_fallback(kernel, mesh, (center, approach, roll), settings, lambda r: r[2])
    gm, sealed, overflow = jax.device_get(stages)
    rows = []
    for i in range(center.shape[0]):
        sol = solve_weights_reference(gm.matrix[i], gm.contact[i], gm.pressure[i], gripper)
        rows.append(
            dict(
                q=math.exp(-math.sqrt(max(2 * sol["value"], 1e-16))),
                feasible=sol["feasible"],
                wrench=sol["wrench"],
                violation=sol["violation"],
            )
        )
    result = GraspResult(
        q=np.array([r["q"] for r in rows], np.float32),
        feasible=np.array([r["feasible"] for r in rows]),
        pressure=np.asarray(gm.pressure),
        contact_area=np.asarray(gm.contact_area),
        vacuum_area=np.asarray(gm.vacuum_area),
        n_contact=np.sum(gm.contact, axis=1),
        sealed_radius=np.asarray(sealed),
        wrench=np.stack([r["wrench"] for r in rows]).astype(np.float32),
        violation=np.array([r["violation"] for r in rows], np.float32),
        overflow=np.asarray(overflow),
    )
    return result if batched else jax.tree.map(lambda x: x[0], result)
