"""The JAX weight QP against the exact Clarabel reference, and both against hand-solved QPs.

Grasp batches here hold 33–64 grasps, so they all pad to the 64-grasp compile that the other test
modules share (batched calls pad to powers of two); every mesh is in the 4096-face bucket.
"""

from __future__ import annotations

import functools
import math

import clarabel
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
import trimesh
from scipy import sparse

from vacgrasp_jax.sim.qp import IDEAL_WRENCH, quality_from_value, solve_weights, wrench_limits
from vacgrasp_jax.sim.quality import grasp_details, grasp_quality
from vacgrasp_jax.sim.reference import grasp_quality_reference, solve_weights_reference
from vacgrasp_jax.types import Gripper, Settings
from vacgrasp_jax.world.meshes import load_folder, to_trimesh
from vacgrasp_jax.world.objects import default_objects

GRIPPER = Gripper()
SETTINGS = Settings()
CONE = math.radians(20.0)  # approach tilted uniformly within this cone about the inward normal
WIDE_CONES = (math.radians(35.0), math.radians(60.0))  # past the friction cone's edge (~17–20°)
GRASPS_PER_MESH = 32  # 8 YCB + 2 embedded meshes: 320 grasps, in the shared 32-grasp batch
EMBEDDED = ("cube", "torus")  # embedded objects in the YCB fixture's 4096-face bucket
Q_TOL = 1e-3
REQUIRED_FRACTION = 0.99


def tilted_within_cone(axis: np.ndarray, cone: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) unit vectors uniform on the spherical cap of half-angle `cone` about each axis."""
    axis = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    cos_t = rng.uniform(math.cos(cone), 1.0, len(axis))
    sin_t = np.sqrt(1.0 - cos_t**2)
    phi = rng.uniform(0.0, 2 * math.pi, len(axis))
    helper = np.where(np.abs(axis[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(axis, u)
    return cos_t[:, None] * axis + sin_t[:, None] * (
        np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
    )


def random_grasps(mesh, n: int, seed: int, cone: float = CONE) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface points and approaches within `cone` of the inward normal."""
    surface = to_trimesh(mesh)
    points, faces = trimesh.sample.sample_surface(surface, n, seed=seed)
    inward = -np.asarray(surface.face_normals)[faces]
    return np.asarray(points), tilted_within_cone(inward, cone, np.random.default_rng(seed))


def compare(meshes: dict, cone: float = CONE) -> dict:
    """JAX and Clarabel results for `GRASPS_PER_MESH` random grasps within `cone` on each mesh."""
    rows = dict(name=[], q_jax=[], q_ref=[], feasible_jax=[], feasible_ref=[], overflow=[])
    for seed, (name, mesh) in enumerate(sorted(meshes.items())):
        assert mesh.n_faces == 4096, f"{name}: keep the test meshes in one face bucket"
        centers, approaches = random_grasps(mesh, GRASPS_PER_MESH, seed, cone)
        fast = jax.device_get(grasp_quality(mesh, centers, approaches, GRIPPER, settings=SETTINGS))
        exact = grasp_quality_reference(mesh, centers, approaches, GRIPPER, settings=SETTINGS)
        # One projection, so one sealed ring (the QP does not enter it).
        np.testing.assert_array_equal(fast.sealed_radius, exact.sealed_radius)
        rows["name"] += [name] * GRASPS_PER_MESH
        rows["q_jax"].append(fast.q)
        rows["q_ref"].append(exact.q)
        rows["feasible_jax"].append(fast.feasible)
        rows["feasible_ref"].append(exact.feasible)
        rows["overflow"].append(fast.overflow | exact.overflow)
    return {k: np.array(v) if k == "name" else np.concatenate(v) for k, v in rows.items()}


def agreement_report(rows: dict) -> tuple[float, float, float, str]:
    dq = np.abs(rows["q_jax"].astype(np.float64) - rows["q_ref"])
    within = float(np.mean(dq <= Q_TOL))
    flags = float(np.mean(rows["feasible_jax"] == rows["feasible_ref"]))
    worst = np.argsort(dq)[::-1][:5]
    lines = [
        f"{len(dq)} grasps: |Δq| <= {Q_TOL:g} on {within:.2%}, max |Δq| = {dq.max():.2e}, "
        f"feasible flags agree on {flags:.2%} "
        f"({int(np.sum(rows['feasible_ref']))} feasible per Clarabel, "
        f"{int(np.sum(rows['overflow']))} with culling overflow)",
        "worst: "
        + "; ".join(
            f"{rows['name'][i]} q_jax={rows['q_jax'][i]:.5f} q_ref={rows['q_ref'][i]:.5f} "
            f"feasible {bool(rows['feasible_jax'][i])}/{bool(rows['feasible_ref'][i])}"
            for i in worst
        ),
    ]
    return within, flags, float(dq.max()), "\n".join(lines)


@pytest.fixture(scope="module")
def embedded_rows() -> dict:
    objects = default_objects()
    return compare({name: objects[name] for name in EMBEDDED})


@pytest.fixture(scope="module")
def ycb_rows(ycb_fixture_dir) -> dict:
    return compare(load_folder(ycb_fixture_dir, budget=False))


def test_jax_matches_clarabel_on_random_grasps(ycb_rows, embedded_rows):
    rows = {k: np.concatenate([ycb_rows[k], embedded_rows[k]]) for k in ycb_rows}
    assert len(rows["q_jax"]) >= 300
    within, flags, _, report = agreement_report(rows)
    print(report)
    assert within >= REQUIRED_FRACTION and flags >= REQUIRED_FRACTION, report


def test_jax_matches_clarabel_on_embedded_objects(embedded_rows):
    """The same comparison without downloaded meshes (runs where the YCB fixture is absent)."""
    within, flags, _, report = agreement_report(embedded_rows)
    print(report)
    assert within >= REQUIRED_FRACTION and flags >= REQUIRED_FRACTION, report


def test_jax_matches_clarabel_on_wide_cone_grasps():
    """Approaches within 35° and 60° of the normal, on the embedded objects: the elastic optimum
    and the flag must also be right where the limits cannot all be met, and where an active limit
    drives both its slack and its violation to zero (float32's hardest case for the solver)."""
    objects = default_objects()
    meshes = {name: objects[name] for name in EMBEDDED}
    parts = [compare(meshes, cone) for cone in WIDE_CONES]
    rows = {k: np.concatenate([part[k] for part in parts]) for k in parts[0]}
    within, flags, _, report = agreement_report(rows)
    print(report)
    assert np.sum(~rows["feasible_ref"]) >= 15, report  # the sample does reach past the cone
    assert within >= REQUIRED_FRACTION and flags >= REQUIRED_FRACTION, report


# -------------------------------------------------------------------------------------------------
# Clarabel's elastic problem against the paper's hard QP.


def hard_qp(matrix: np.ndarray, contact: np.ndarray, pressure: float, gripper: Gripper):
    """The paper's QP (22)–(29) solved directly: (status, y = ĜW, value); y, value None if none.

    Written independently of `reference` (no slack variables at all): variables (W, y) over the
    triangles in contact (the others are fixed at 1 and have zero columns), min ½‖y − Λ̂‖² subject
    to y = ĜW, ΣW = n, the weight box (28) and l(p) ≤ y ≤ u(p) (23)–(26).
    """
    g = np.asarray(matrix, np.float64)[:, np.asarray(contact, bool)]
    n = g.shape[1]
    target = np.asarray(IDEAL_WRENCH)
    lower, upper = (np.asarray(x, np.float64) for x in wrench_limits(float(pressure), gripper))
    sigma = gripper.weight_spread
    P = sparse.block_diag([sparse.csc_matrix((n, n)), sparse.identity(4)], format="csc")
    q = np.concatenate([np.zeros(n), -target])
    eye_n, eye_4 = sparse.identity(n), sparse.identity(4)
    zero_n4, zero_4n = sparse.csc_matrix((n, 4)), sparse.csc_matrix((4, n))
    A = sparse.bmat(
        [
            [sparse.csc_matrix(g), -eye_4],  # Ĝ W − y = 0
            [sparse.csc_matrix(np.ones((1, n))), None],  # Σ W = n
            [eye_n, zero_n4],  # W ≤ 1 + σ
            [-eye_n, zero_n4],  # W ≥ 1 − σ
            [zero_4n, eye_4],  # y ≤ u
            [zero_4n, -eye_4],  # y ≥ l
        ],
        format="csc",
    )
    b = np.concatenate(
        [np.zeros(4), [n], np.full(n, 1 + sigma), np.full(n, sigma - 1), upper, -lower]
    )
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
    cones = [clarabel.ZeroConeT(5), clarabel.NonnegativeConeT(A.shape[0] - 5)]
    solution = clarabel.DefaultSolver(P, q, A, b, cones, settings).solve()
    if solution.status not in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
        return solution.status, None, None
    y = np.asarray(solution.x)[n:]
    return solution.status, y, 0.5 * float(np.sum((y - target) ** 2))


@pytest.fixture(scope="module")
def example_matrices() -> list[tuple[str, object]]:
    """Grasp matrices of a few grasps: flat, tilted inside and outside the friction cone, curved."""
    objects = default_objects()
    cube, sphere = objects["cube"], objects["sphere"]
    cases = []
    for degrees in (0.0, 8.0, 14.0, 25.0, 35.0):
        a = math.radians(degrees)
        cases.append(
            (
                f"cube top tilted {degrees:g}°",
                cube,
                [0.0, 0.0, 0.06],
                [math.sin(a), 0, -math.cos(a)],
            )
        )
    for offset in (0.0, 0.01, 0.02):
        top = [offset, 0.0, 0.04 + math.sqrt(0.04**2 - offset**2)]
        cases.append((f"sphere {offset * 1e3:g} mm off the pole", sphere, top, [0.0, 0.0, -1.0]))
    out = []
    for name, mesh, center, approach in cases:
        details = grasp_details(mesh, center, approach, GRIPPER, settings=SETTINGS)
        assert not bool(details.result.overflow)
        out.append((name, jax.device_get(details.matrix)))
    return out


def test_elastic_reference_equals_hard_qp_when_feasible(example_matrices):
    n_feasible = n_infeasible = 0
    target = np.asarray(IDEAL_WRENCH)
    for name, gm in example_matrices:
        ref = solve_weights_reference(gm.matrix, gm.contact, float(gm.pressure), GRIPPER)
        status, y_hard, value_hard = hard_qp(gm.matrix, gm.contact, float(gm.pressure), GRIPPER)
        residual = 0.5 * float(np.sum((ref["wrench"] - target) ** 2))
        w = ref["weights"][gm.contact]
        sigma = GRIPPER.weight_spread
        assert np.all(w >= 1 - sigma - 1e-7) and np.all(w <= 1 + sigma + 1e-7), name
        assert w.sum() == pytest.approx(len(w), abs=1e-6), name
        np.testing.assert_allclose(gm.matrix @ ref["weights"], ref["wrench"], atol=1e-9)
        if ref["feasible"]:
            n_feasible += 1
            assert y_hard is not None, f"{name}: the hard QP failed ({status})"
            assert ref["violation"] <= 1e-7, name
            assert ref["value"] == pytest.approx(residual, abs=1e-9), name
            # Exact penalty: the elastic optimum is the hard optimum (the wrench y is unique).
            # The objective is ½‖y − Λ‖², so a duality gap ε leaves y within √(2ε) of the
            # optimum: at the solvers' gap tolerance (1e-10, relative to values ~1) that is
            # ~1.4e-5, and two formulations can differ by that much (observed 1.5e-5 on the
            # sphere 10 mm off its pole) while their values agree to 1e-9.
            gap = np.abs(ref["wrench"] - y_hard)
            assert np.all(gap <= 3e-5), f"{name}: {ref['wrench']} vs {y_hard}"
            assert ref["value"] == pytest.approx(value_hard, rel=1e-5, abs=1e-9), name
        else:
            n_infeasible += 1
            assert status == clarabel.SolverStatus.PrimalInfeasible, f"{name}: {status}"
            assert ref["violation"] > 1e-6, name
            assert ref["value"] > residual, name
    # The cases span both sides of the friction cone's edge (DESIGN §3: ~17–20° at μ = 0.5).
    assert n_feasible >= 3 and n_infeasible >= 1, (n_feasible, n_infeasible)


# -------------------------------------------------------------------------------------------------
# Tiny QPs with known answers.


def slsqp_elastic(matrix: np.ndarray, contact: np.ndarray, pressure: float, gripper: Gripper):
    """The elastic QP of `qp` by brute force (SLSQP, float64), in slack form: (y, value).

    SLSQP needs O(1) scales: the torque row is divided by r_G (a force, like the others), so the
    slacks all carry the same price κ. It is restarted from a few points and the best is kept.
    """
    g = np.asarray(matrix, np.float64)[:, contact]
    n = g.shape[1]
    scale = np.array([1.0, 1.0, 1.0, 1.0 / gripper.pad_radius])
    gs = g * scale[:, None]
    target = np.asarray(IDEAL_WRENCH) * scale
    lower, upper = (np.asarray(x, np.float64) * scale for x in wrench_limits(pressure, gripper))
    metric = 1.0 / scale**2  # ½‖y − Λ̂‖² in the unscaled wrench
    kappa, sigma = gripper.infeasible_penalty, gripper.weight_spread

    def objective(x):
        r = gs @ x[:n] - target
        return 0.5 * np.sum(metric * r**2) + kappa * np.sum(x[n:])

    def gradient(x):
        return np.concatenate([gs.T @ (metric * (gs @ x[:n] - target)), np.full(4, kappa)])

    eye = np.eye(4)
    constraints = [
        dict(
            type="eq",
            fun=lambda x: np.array([x[:n].sum() - n]),
            jac=lambda x: np.concatenate([np.ones(n), np.zeros(4)])[None],
        ),
        dict(
            type="ineq",
            fun=lambda x: upper + x[n:] - gs @ x[:n],
            jac=lambda x: np.hstack([-gs, eye]),
        ),
        dict(
            type="ineq",
            fun=lambda x: gs @ x[:n] - lower + x[n:],
            jac=lambda x: np.hstack([gs, eye]),
        ),
    ]
    bounds = [(1 - sigma, 1 + sigma)] * n + [(0.0, None)] * 4
    rng = np.random.default_rng(0)
    best = None
    for start in range(4):
        w0 = np.ones(n) if start == 0 else rng.uniform(1 - sigma, 1 + sigma, n)
        y0 = gs @ w0
        x0 = np.concatenate([w0, np.maximum(0.0, np.maximum(y0 - upper, lower - y0))])
        result = scipy.optimize.minimize(
            objective,
            x0,
            jac=gradient,
            method="SLSQP",
            bounds=bounds,
            constraints=constraints,
            options=dict(ftol=1e-12, maxiter=2000),
        )
        # Status 8 ("positive directional derivative") is SLSQP stopping at the optimum when
        # ftol is below what float64 resolves; the point is checked for feasibility instead.
        assert result.status in (0, 8), result.message
        w, t = result.x[:n], result.x[n:]
        y = gs @ w
        assert abs(w.sum() - n) <= 1e-8 and np.all(t >= -1e-12)
        assert np.all(y <= upper + t + 1e-8) and np.all(y >= lower - t - 1e-8)
        if best is None or result.fun < best.fun:
            best = result
    y = g @ best.x[:n]
    lower, upper = (np.asarray(x, np.float64) for x in wrench_limits(pressure, gripper))
    gap = np.maximum(lower - y, 0) + np.maximum(y - upper, 0)
    value = 0.5 * float(np.sum((y - np.asarray(IDEAL_WRENCH)) ** 2))
    return y, value + kappa * float(scale @ gap)  # c = (1, 1, 1, 1/r_G) = scale


N_JAX = 10  # tiny problems go to the JAX solver padded to this many triangles: one compile


@functools.cache
def _jax_solver():
    return jax.jit(lambda m, c, p: solve_weights(m, c, p, GRIPPER, SETTINGS.qp_iterations))


def solve_jax(matrix: np.ndarray, contact: np.ndarray, pressure: float):
    """`solve_weights` on the problem padded with triangles out of contact (zero columns, weight
    fixed at 1, as `grasp_matrix` leaves them): the same QP, in one shape. Returns the solution
    cut back to the problem's n."""
    n = matrix.shape[1]
    padded = np.zeros((4, N_JAX))
    padded[:, :n] = matrix
    mask = np.zeros(N_JAX, bool)
    mask[:n] = contact
    sol = jax.device_get(
        _jax_solver()(jnp.asarray(padded, jnp.float32), jnp.asarray(mask), jnp.float32(pressure))
    )
    assert np.all(sol.weights[n:] == 1.0)
    return sol.replace(weights=sol.weights[:n])


def tiny_problem(n: int, seed: int, pressure: float, n_off: int) -> tuple:
    """A pad-like Ĝ (4, n): mostly normal force, some shear and torque, n_off triangles out of
    contact (zero columns, as `grasp_matrix` makes them)."""
    rng = np.random.default_rng(seed)
    fz = rng.uniform(0.5, 1.5, n) / n
    shear = rng.normal(0.0, 0.25, (2, n)) / n
    arm = rng.uniform(-0.02, 0.02, n)
    matrix = np.stack([shear[0], shear[1], fz, arm * shear[1] - 0.3 * arm * shear[0]]) * pressure
    contact = np.ones(n, bool)
    contact[rng.choice(n, n_off, replace=False)] = False
    matrix[:, ~contact] = 0.0
    return matrix, contact, pressure


ANALYTIC = [
    # n equal columns (0, 0, 0.9/n, 0): y = (0, 0, 0.9, 0) whatever W; F_z ≤ p holds at p = 1.
    ("equal columns, feasible", np.tile([[0.0], [0.0], [0.9 / 6], [0.0]], 6), 1.0, 0.005, True),
    # The same at p = 0.5: F_z exceeds p by 0.4, V = ½·0.1² + κ·0.4.
    ("equal columns, F_z over p", np.tile([[0.0], [0.0], [0.9 / 6], [0.0]], 6), 0.5, 4.005, False),
    # Shear 0.4 against the limit (√3/3)·0.5·p = 0.2887 at p = 1: V = ½(0.4² + 0.1²) + κ(0.4 − k).
    (
        "equal columns, slipping",
        np.tile([[0.4 / 5], [0.0], [0.9 / 5], [0.0]], 5),
        1.0,
        0.5 * (0.4**2 + 0.1**2) + 10.0 * (0.4 - math.sqrt(3) / 3 * 0.5),
        False,
    ),
    # Two column kinds α = 0.15 and β = 0.05 (two of each): the best W puts 1 + σ on α and
    # 1 − σ on β, y_z = 2·0.15·1.1 + 2·0.05·0.9 = 0.42, V = ½·0.58².
    (
        "box-active weights",
        np.array([[0.0] * 4, [0.0] * 4, [0.15, 0.15, 0.05, 0.05], [0.0] * 4]),
        1.0,
        0.5 * 0.58**2,
        True,
    ),
]


def check_jax_solution(sol, y, value, contact, case):
    """solve_weights (float32, fixed interior-point budget) against an exact (y, value)."""
    q_exact = math.exp(-math.sqrt(2 * value))
    q_jax = float(quality_from_value(sol.value))
    assert q_jax == pytest.approx(q_exact, abs=Q_TOL), f"{case}: q {q_jax} vs {q_exact}"
    np.testing.assert_allclose(sol.wrench, y, atol=1e-3, err_msg=case)
    w = np.asarray(sol.weights, np.float64)
    sigma = GRIPPER.weight_spread
    assert np.all(w[~contact] == 1.0), case
    assert np.all(w >= 1 - sigma - 1e-6) and np.all(w <= 1 + sigma + 1e-6), case
    assert w.sum() == pytest.approx(len(w), rel=1e-3), f"{case}: Σw = {w.sum()}"


@pytest.mark.parametrize(
    ("name", "matrix", "pressure", "value", "feasible"), ANALYTIC, ids=[a[0] for a in ANALYTIC]
)
def test_tiny_qp_analytic(name, matrix, pressure, value, feasible):
    contact = np.ones(matrix.shape[1], bool)
    ref = solve_weights_reference(matrix, contact, pressure, GRIPPER)
    assert ref["value"] == pytest.approx(value, rel=1e-7), name
    assert ref["feasible"] == feasible, name
    y, v = slsqp_elastic(matrix, contact, pressure, GRIPPER)
    assert v == pytest.approx(value, rel=1e-7), name
    np.testing.assert_allclose(ref["wrench"], y, atol=1e-7, err_msg=name)
    sol = solve_jax(matrix, contact, pressure)
    check_jax_solution(sol, y, value, contact, name)
    assert (float(sol.violation) <= 1e-4) == feasible, name


@pytest.mark.parametrize("n", [4, 7, 10])
def test_tiny_qp_brute_force(n):
    """Random pad-like QPs: JAX (float32 interior point) and Clarabel against SLSQP in float64."""
    for seed in range(6):
        pressure = (1.0, 0.7, 0.35)[seed % 3]
        matrix, contact, pressure = tiny_problem(n, 100 * n + seed, pressure, n_off=seed % 2)
        case = f"n={n} seed={seed} p={pressure}"
        y, value = slsqp_elastic(matrix, contact, pressure, GRIPPER)
        ref = solve_weights_reference(matrix, contact, pressure, GRIPPER)
        assert ref["value"] == pytest.approx(value, rel=1e-6), case
        gap = np.abs(ref["wrench"] - y)
        assert np.all(gap <= [1e-5, 1e-5, 1e-5, 1e-6]), f"{case}: {ref['wrench']} vs {y}"
        sol = solve_jax(matrix, contact, pressure)
        check_jax_solution(sol, y, value, contact, case)
