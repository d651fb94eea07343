"""Steps 5–6: the weight QP (paper (22)–(29)) and the grasp quality (10)–(12), in JAX.

With Ĝ = G / A^G and Λ̂ = Λ / A^G = (0, 0, 1, 0), the paper's problem is

    min_W ½‖Ĝ W − Λ̂‖²   s.t.  1 − σ_W ≤ w_j ≤ 1 + σ_W,  Σ w_j = n,  l(p) ≤ Ĝ W ≤ u(p),

with the wrench limits (23)–(26): |F_x|, |F_y| ≤ (√3/3) μ p, 0 ≤ F_z ≤ p, |T_z| ≤ (√3/3) μ r_G p.

Infeasible grasps. A tilted contact soon asks for more friction than (23)–(24) allow, and then no
W satisfies the limits. We solve the *elastic* problem instead: the limits move into the objective as
κ Σ_i c_i·dist(y_i, [l_i, u_i]) (c = (1, 1, 1, 1/r_G), so every violation is a force). For κ above
the limits' multipliers this is an exact penalty: a feasible grasp gets the paper's optimum, and
`feasible` says whether the optimum violates nothing. The quality is q = exp(−√(2V)) with V the
optimal value: on feasible grasps that is eq. (11), exp(−‖s(GW − Λ)‖); on infeasible ones it falls
smoothly with the violation (q → 0 as the contact slips), so q is continuous across the friction
cone's edge and differentiable everywhere.

Solver. ADMM in the form of OSQP (Stellato et al. 2020) with a fixed iteration budget. The linear
system (P + σI + Aᵀ R A) has the form diag + U C Uᵀ with U = [Ĝᵀ, 1] of rank 5 (P = ĜᵀĜ has rank
≤ 4), so each iteration costs O(n) through the Woodbury identity; nothing n × n is ever built.
Wrench rows are scaled to unit norm (float32 ADMM needs it), the cost is scaled to unit curvature,
and the step size ρ is fixed (measured against Clarabel: adapting it as OSQP does made the fixed
budget converge worse here).

Derivatives. The solver runs under `stop_gradient`; the optimal value is then re-evaluated as the
Lagrangian at the solver's (W*, λ*), whose gradient with respect to Ĝ and p is the exact derivative
of the optimal value (envelope theorem). No iteration is unrolled.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from vacgrasp_jax.types import Gripper

IDEAL_WRENCH = (0.0, 0.0, 1.0, 0.0)  # Λ̂ = Λ / A^G with max(p) = 1 (10)
# A limit counts as met with equality within this fraction of p (the solver is iterative).
ACTIVE_TOL = 1e-4
# ADMM step size on the scaled problem, chosen by comparison with Clarabel on YCB grasps.
RHO = 3.0


@struct.dataclass
class QPSolution:
    """Solution of the weight QP of one grasp.

    Attributes:
      weights: (n_triangles,) W; 1 for triangles out of contact.
      multipliers: (4,) λ of the wrench limits (positive: upper limit, negative: lower), per unit
        of normalised wrench.
      wrench: (4,) Ĝ W.
      value: () optimal value V of the elastic problem.
      violation: () largest weighted wrench-limit violation c_i·dist(y_i, [l_i, u_i]).
    """

    weights: jax.Array
    multipliers: jax.Array
    wrench: jax.Array
    value: jax.Array
    violation: jax.Array


def wrench_limits(pressure: jax.Array, gripper: Gripper) -> tuple[jax.Array, jax.Array]:
    """(lower, upper) limits of Ĝ W from (22)–(26); F_v / A^G = p."""
    k = math.sqrt(3.0) / 3.0 * gripper.friction
    upper = pressure * jnp.array([k, k, 1.0, k * gripper.pad_radius])
    lower = pressure * jnp.array([-k, -k, 0.0, -k * gripper.pad_radius])
    return lower, upper


def violation_weights(gripper: Gripper) -> jax.Array:
    """c: torque violations are divided by r_G so that every violation is a force."""
    return jnp.array([1.0, 1.0, 1.0, 1.0 / gripper.pad_radius])


def elastic_value(weights, multipliers, matrix, pressure, gripper) -> jax.Array:
    """V at fixed W, written so that its gradient in (Ĝ, p) is dV/d(Ĝ, p) (envelope theorem).

    The value is the elastic objective itself. Its gradient through a violated limit is the exact
    multiplier κ c_i; through a limit that is met with equality (a kink of the penalty) it must be
    the solver's multiplier λ_i, which the added term carries (its value there is zero).
    """
    lower, upper = wrench_limits(pressure, gripper)
    penalty = gripper.infeasible_penalty * violation_weights(gripper)
    wrench = matrix @ weights
    residual = wrench - jnp.asarray(IDEAL_WRENCH)
    over, under = wrench - upper, lower - wrench
    value = 0.5 * residual @ residual + penalty @ (jnp.maximum(over, 0.0) + jnp.maximum(under, 0.0))
    tol = ACTIVE_TOL * jnp.maximum(pressure, 1e-6)
    up = jnp.where(jnp.abs(over) <= tol, jnp.clip(multipliers, 0.0, penalty), 0.0)
    down = jnp.where(jnp.abs(under) <= tol, jnp.clip(-multipliers, 0.0, penalty), 0.0)
    return value + up @ over + down @ under


def solve_weights(
    matrix: jax.Array,
    contact: jax.Array,
    pressure: jax.Array,
    gripper: Gripper,
    iterations: int = 150,
) -> QPSolution:
    """Solve the elastic weight QP for one grasp (see module doc). No gradient flows through it."""
    matrix, pressure = jax.lax.stop_gradient((matrix, pressure))
    n = matrix.shape[1]
    sigma_w = gripper.weight_spread
    penalty = gripper.infeasible_penalty * violation_weights(gripper)
    lower, upper = wrench_limits(pressure, gripper)
    target = jnp.asarray(IDEAL_WRENCH)

    # Scaling: wrench rows to unit norm, cost to unit curvature.
    row_norm = jnp.sqrt(jnp.sum(matrix**2, axis=1))
    d = jnp.where(row_norm > 1e-12, 1.0 / jnp.maximum(row_norm, 1e-12), 1.0)
    curvature = jnp.sum(row_norm**2)
    cost = jnp.where(curvature > 1e-12, 1.0 / jnp.maximum(curvature, 1e-12), 1.0)
    scaled = matrix * d[:, None]  # (4, n) D Ĝ
    w_lower, w_upper = d * lower, d * upper
    w_penalty = cost * penalty / d  # penalty per unit of scaled row
    lin = -cost * (matrix.T @ target)  # q
    box_lo = jnp.where(contact, 1.0 - sigma_w, 1.0)
    box_hi = jnp.where(contact, 1.0 + sigma_w, 1.0)

    sigma = 1e-6
    rho_eq_factor = 1e3
    alpha = 1.6
    # Uᵀ (5, n): unit-norm rows (the scaled wrench rows and 1/√n), so that the 5 × 5 Woodbury
    # matrix stays well conditioned in float32 even where a row is nearly parallel to 1.
    root_n = math.sqrt(n)
    gram = jnp.concatenate([scaled, jnp.full((1, n), 1.0 / root_n)], axis=0)

    def factor(rho):
        rho_box = jnp.where(contact, rho, rho * rho_eq_factor)
        diag = sigma + rho_box  # (n,)
        c = jnp.concatenate([cost / d**2 + rho, jnp.array([rho * rho_eq_factor])])
        inner = jnp.diag(1.0 / c) + (gram / diag) @ gram.T  # C⁻¹ + Uᵀ D⁻¹ U
        return rho_box, diag, jnp.linalg.inv(inner)

    def solve(rhs, diag, inner_inv):
        t = rhs / diag
        return t - (gram.T @ (inner_inv @ (gram @ t))) / diag

    def step(carry, _):
        x, z_box, z_sum, z_w, y_box, y_sum, y_w, rho, rho_box, diag, inner_inv = carry
        rho_sum = rho * rho_eq_factor
        rhs = (
            sigma * x
            - lin
            + (rho_box * z_box - y_box)
            + (rho_sum * z_sum - y_sum) / root_n
            + scaled.T @ (rho * z_w - y_w)
        )
        xt = solve(rhs, diag, inner_inv)
        x_new = alpha * xt + (1 - alpha) * x
        v_box = alpha * xt + (1 - alpha) * z_box
        v_sum = alpha * jnp.sum(xt) / root_n + (1 - alpha) * z_sum
        v_w = alpha * (scaled @ xt) + (1 - alpha) * z_w
        z_box_new = jnp.clip(v_box + y_box / rho_box, box_lo, box_hi)
        z_sum_new = jnp.asarray(root_n, x.dtype)
        u = v_w + y_w / rho
        excess = u - jnp.clip(u, w_lower, w_upper)
        z_w_new = u - jnp.clip(excess, -w_penalty / rho, w_penalty / rho)
        y_box = y_box + rho_box * (v_box - z_box_new)
        y_sum = y_sum + rho_sum * (v_sum - z_sum_new)
        y_w = y_w + rho * (v_w - z_w_new)
        return (
            x_new,
            z_box_new,
            z_sum_new,
            z_w_new,
            y_box,
            y_sum,
            y_w,
            rho,
            rho_box,
            diag,
            inner_inv,
        ), None

    rho = jnp.asarray(RHO, matrix.dtype)
    x0 = jnp.ones(n)
    carry = (
        x0,
        x0,
        jnp.asarray(root_n, matrix.dtype),
        scaled @ x0,
        jnp.zeros(n),
        jnp.zeros(()),
        jnp.zeros(4),
        rho,
        *factor(rho),
    )
    carry, _ = jax.lax.scan(step, carry, None, length=iterations)

    x, y_w = carry[0], carry[6]
    weights = jnp.clip(x, box_lo, box_hi)
    multipliers = d * y_w / cost
    wrench = matrix @ weights
    lower_gap = jnp.maximum(lower - wrench, 0.0)
    upper_gap = jnp.maximum(wrench - upper, 0.0)
    violation = jnp.max(violation_weights(gripper) * (lower_gap + upper_gap))
    value = elastic_value(weights, multipliers, matrix, pressure, gripper)
    return QPSolution(weights, multipliers, wrench, value, violation)


def quality_from_value(value: jax.Array) -> jax.Array:
    """q = exp(−√(2V)) (11); √ made safe at V = 0."""
    two_v = 2.0 * jnp.maximum(value, 0.0)
    return jnp.exp(-jnp.sqrt(jnp.where(two_v > 1e-16, two_v, 1e-16)))
