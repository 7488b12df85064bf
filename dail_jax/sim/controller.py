"""Cartesian controller: target TCP pose (world) -> arm joint position targets.

Choice: iterated damped least squares (DLS) on the closed-form UR5 DH
Jacobian, seeded with the measured joint vector, IK_ITERS fixed iterations.

Why (measured on 200 random steps of up to 4 cm and 0.1 rad per axis from
random poses around home, both arms, float64; docs/SIM.md):
- One DLS step from the measured state -- what a single MJX-Jacobian DLS
  update per control step amounts to -- leaves the linearisation error in
  the command: up to 7.8 mm and 2.6 deg per control step. 2 iterations:
  0.09 mm / 0.02 deg; 3: 0.0002 mm; IK_ITERS = 4 is at float32 precision.
  Re-evaluating the 6-joint DH chain and its closed-form Jacobian is a few
  hundred flops, negligible next to the 20 MJX substeps of a control step, and
  needs no extra MJX kinematics pass (which the MJX Jacobian would).
- Analytic UR5 IK is exact but has 8 branches and is ill-conditioned near
  the wrist singularity (q5 = 0); branch choice + singularity handling is more
  code for no measurable gain over warm-started DLS, which stays on the
  current branch by construction and degrades gracefully (damping) at
  singularities.
The same code runs in numpy (tests, CPU tools) and jnp (inside jit/vmap).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dail_jax.sim import kinematics as K

IK_ITERS = 4
IK_DAMPING = 1e-2  # lambda of DLS (m / rad scale)
IK_MAX_DQ = 0.5  # rad per iteration: keeps a far target from flipping the arm


def solve_ik(arm, q0, pos, rot, iters: int = IK_ITERS, damping: float = IK_DAMPING, xp=jnp):
    """Joint vector (6,) whose TCP pose approaches (pos (3,), rot (3,3)) in world.

    ``arm``: a name or its base pose (``kinematics.base_frame``). In JAX the iterations are a
    fori_loop: one traced copy of the DH chain instead of ``iters`` (the evaluator's program is
    compiled from every op it traces)."""
    eye = xp.eye(6, dtype=q0.dtype) if xp is jnp else np.eye(6)

    def iterate(_, q):
        p, r, jac = K.tcp_pose_and_jacobian(arm, q, xp)
        err = xp.concatenate([pos - p, K.rotation_error(r, rot, xp)])
        dq = jac.T @ xp.linalg.solve(jac @ jac.T + (damping**2) * eye, err)
        return q + xp.clip(dq, -IK_MAX_DQ, IK_MAX_DQ)

    if xp is jnp:
        return jax.lax.fori_loop(0, iters, iterate, q0)
    q = q0
    for i in range(iters):
        q = iterate(i, q)
    return q


def pose_error(arm: str, q, pos, rot, xp=np):
    """(position error m, rotation error rad) of joint vector q against a target pose."""
    p, r, _ = K.tcp_pose_and_jacobian(arm, q, xp)
    return xp.linalg.norm(pos - p), xp.linalg.norm(K.rotation_error(r, rot, xp))
