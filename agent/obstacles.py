"""The obstacle term of the law, pure: repulsion from and velocity alignment with beta-agents.

Olfati-Saber, "Flocking for multi-agent dynamic systems: algorithms and theory", IEEE TAC
51(3), 2006, Algorithm 3 (its eq. (59), the beta term): for every beta-agent k that agent i
senses (qhat_ik, phat_ik, made by the world from the obstacle's boundary,
``protocol.environment.beta_agents``),

    u_i += c1_beta phi_beta(||qhat_ik - q_i||_sigma) n_ik
           + c2_beta b_ik (phat_ik - p_i)

with ||z||_sigma = sigma(||z||) (the law's sigma-norm, eps of the agent), d_beta = sigma(d'),
n_ik = (qhat_ik - q_i) / sqrt(1 + eps ||qhat_ik - q_i||^2),
b_ik = rho_h_beta(||qhat_ik - q_i||_sigma / d_beta),
phi_beta(z) = rho_h_beta(z / d_beta) (sigma_1(z - d_beta) - 1), sigma_1(s) = s / sqrt(1 + s^2).

phi_beta is < 0 inside d' (a push away from the obstacle, along -n_ik) and 0 from d' on, so
an obstacle further than d' adds nothing.  c1_beta = k_bx, c2_beta = k_bv, d' = d_obs,
h_beta = h_obs (``protocol.config.AgentParams``).  With no beta-agent in the observation the
law is the paper's, bit for bit.  Scalar form (:func:`add_beta_terms`, Python floats, the
agent's hot path) and array form (:func:`beta_terms`, the batch engine), in the same order of
operations (docs/model.md, "Obstacles and targets").
"""

from __future__ import annotations

import math

import numpy as np

from agent.norms import rho, rho1, sigma, sigma1


def add_beta_terms(
    x: list[float],
    v: list[float],
    bx: list[list[float]],
    bv: list[list[float]],
    u: list[float],
    k_bx: float,
    k_bv: float,
    eps: float,
    d_beta: float,
    h_b: float,
) -> None:
    """Add every beta-agent's term to ``u`` (Algorithm 3's beta term), in the order given.

    ``d_beta`` is sigma(d') (computed once by the agent).  Per beta-agent: rel = qhat - q,
    z2 = sum of rel^2 in component order, z = sqrt(z2), zs = sigma(z), w = rho(zs / d_beta),
    s = zs - d_beta, phi = w (s / sqrt(1 + s^2) - 1), f = k_bx phi / sqrt(1 + eps z2),
    b = k_bv w; then u[c] = u[c] + (f rel[c] + b (phat[c] - v[c])).
    """
    dim = len(x)
    for qh, ph in zip(bx, bv, strict=True):
        rel = [qh[c] - x[c] for c in range(dim)]
        z2 = 0.0
        for r in rel:
            z2 += r * r
        z = math.sqrt(z2)
        zs = sigma1(z, eps)
        w = rho1(zs / d_beta, h_b)
        if w == 0.0:
            continue  # further than d': no term (the array form adds exact zeros there)
        s = zs - d_beta
        phi = w * (s / math.sqrt(1.0 + s * s) - 1.0)
        f = k_bx * phi / math.sqrt(1.0 + eps * z2)
        b = k_bv * w
        for c in range(dim):
            u[c] = u[c] + (f * rel[c] + b * (ph[c] - v[c]))


def beta_terms(
    rel: np.ndarray,
    dv: np.ndarray,
    k_bx: np.ndarray | float,
    k_bv: np.ndarray | float,
    eps: np.ndarray | float,
    d_beta: np.ndarray | float,
    h_b: np.ndarray | float,
) -> np.ndarray:
    """Array form of :func:`add_beta_terms`, one row per (agent, beta-agent): ``rel`` =
    qhat - q and ``dv`` = phat - p, (P, dim); the gains (P,) or scalars.  Rows beyond d'
    are exact zeros (the caller may sum them in)."""
    z2 = rel[:, 0] * rel[:, 0]
    for c in range(1, rel.shape[1]):
        z2 = z2 + rel[:, c] * rel[:, c]
    z = np.sqrt(z2)
    zs = sigma(z, eps)
    w = rho(zs / d_beta, h_b)
    s = zs - d_beta
    phi = w * (s / np.sqrt(1.0 + s * s) - 1.0)
    f = k_bx * phi / np.sqrt(1.0 + eps * z2)
    b = k_bv * w
    out = f[:, None] * rel + b[:, None] * dv
    return np.where((w == 0.0)[:, None], 0.0, out)
