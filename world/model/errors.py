"""The formation and tracking error (2), the desired point (14), e(t) and the index E_T (18)."""

from __future__ import annotations

import numpy as np

from world.model.unicycle import wrap_angle


def desired_points(
    nbr_xy: np.ndarray,
    nbr_offsets: np.ndarray,
    nbr_weight: np.ndarray,
    ref_xy: np.ndarray,
    mu: np.ndarray,
    own_offset: np.ndarray,
) -> np.ndarray:
    """Desired position X_jd (14, with the erratum mu x_r) over a batch of robots and times.

    nbr_xy: (B, K, T, 2) neighbours' positions; nbr_offsets: (B, K, T, 2) their offsets;
    nbr_weight: (B, K) 1 for a real neighbour, 0 for padding; ref_xy: (B, T, 2) reference
    positions; mu: (B,); own_offset: (B, T, 2). Returns (B, T, 2).
    The position part of z_je equals (N_j + mu_j) (X_jd - X_j).
    """
    gain = nbr_weight.sum(axis=1) + mu  # (B,)
    total = mu[:, None, None] * ref_xy
    for k in range(nbr_xy.shape[1]):  # sequential in k: the same sum in every process
        total = total + nbr_weight[:, k, None, None] * (nbr_xy[:, k] - nbr_offsets[:, k])
    return total / gain[:, None, None] + own_offset


def robot_errors(
    states: np.ndarray,
    offsets: np.ndarray,
    reference: np.ndarray,
    nbr_index: np.ndarray,
    nbr_weight: np.ndarray,
    mu: np.ndarray,
) -> np.ndarray:
    """e_j (2) of every robot on true states at one or more times.

    states: (T, M, 3); offsets: (T, M, 2) pattern in force; reference: (T, 3);
    nbr_index, nbr_weight: (M, K); mu: (M,). Returns (T, M, 3) [e_x, e_y, e_theta] in robot frame.
    """
    nbr = states[:, nbr_index]  # (T, M, K, 3)
    nbr_off = offsets[:, nbr_index]  # (T, M, K, 2)
    xd = desired_points(
        np.moveaxis(nbr[..., :2], 0, 2),
        np.moveaxis(nbr_off, 0, 2),
        nbr_weight,
        np.broadcast_to(reference[None, :, :2], (len(mu), len(reference), 2)),
        mu,
        np.moveaxis(offsets, 0, 1),
    )  # (M, T, 2)
    xd = np.moveaxis(xd, 1, 0)  # (T, M, 2)
    gain = nbr_weight.sum(axis=1) + mu
    theta = states[..., 2]
    z_theta = heading_error(
        theta,
        reference[:, None, 2],
        mu,
        [nbr[:, :, k, 2] for k in range(nbr_index.shape[1])],
        [nbr_weight[:, k] for k in range(nbr_index.shape[1])],
    )
    e_x, e_y = rotate_into_robot(
        gain * (xd[..., 0] - states[..., 0]), gain * (xd[..., 1] - states[..., 1]), theta
    )
    return np.stack([e_x, e_y, z_theta], axis=-1)


def heading_error(
    theta: np.ndarray,
    ref_theta: np.ndarray,
    mu: np.ndarray,
    nbr_thetas: list[np.ndarray],
    nbr_weights: list[np.ndarray],
) -> np.ndarray:
    """e_theta = sum_i w_i wrap(theta_i - theta) + mu wrap(theta_r - theta); args broadcast.

    Summed in neighbour order, so every process adds the same terms in the same order.
    """
    total = mu * wrap_angle(ref_theta - theta)
    for nbr_theta, weight in zip(nbr_thetas, nbr_weights, strict=False):
        total = total + weight * wrap_angle(nbr_theta - theta)
    return total


def rotate_into_robot(
    z_x: np.ndarray, z_y: np.ndarray, theta: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(e_x, e_y) = Rot(theta) (z_x, z_y): world-frame position error into the robot frame."""
    c = np.cos(theta)
    s = np.sin(theta)
    return c * z_x + s * z_y, -s * z_x + c * z_y


def error_norm(errors: np.ndarray, q: np.ndarray) -> np.ndarray:
    """e(t) = sqrt(mean_j e_j^T Q e_j): errors (T, M, 3), q (3,) diagonal of Q -> (T,)."""
    return np.sqrt(np.mean(np.sum(errors**2 * q, axis=-1), axis=-1))


def performance_index(error_t: np.ndarray, dt_s: float) -> float:
    """E_T (18) as the left Riemann sum sum_{k<K} e(t_k) dt over the run's K steps.

    error_t: (K + 1,) e(t_0..t_K); the last sample closes the run and is not integrated.
    """
    return float(np.sum(error_t[:-1]) * dt_s)


def min_distance(states: np.ndarray) -> float:
    """The smallest distance between two robots' positions, states (M, 3); NaN if M < 2."""
    if len(states) < 2:
        return float("nan")
    if len(states) > 64:  # all pairs grow as M^2; the nearest neighbour of each as M log M
        from scipy.spatial import cKDTree

        xy = states[:, :2]
        return float(cKDTree(xy).query(xy, k=2)[0][:, 1].min())
    gaps = states[:, None, :2] - states[None, :, :2]
    distance = np.hypot(gaps[..., 0], gaps[..., 1])
    return float(distance[np.triu_indices(len(states), 1)].min())
