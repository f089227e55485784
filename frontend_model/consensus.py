"""Consensus over all agents, eq. (15): pairwise estimates -> mutually consistent poses.

Eq. (15) as printed averages `x_i^{k-1} + x_ij` over the neighbours j, with x_ij = x_j - x_i:
that is the neighbour's pose, not a new estimate of agent i. We use the reading that makes it a
fixed-point iteration: each neighbour j proposes a pose for i from its own current pose and the
pair estimate, on SE(2) (T_w_i = T_w_j T_j_i), and i moves to the g-weighted mean of the
proposals (weighted mean of translations, weighted circular mean of headings). The anchor agent
(the first one, or `anchor`) fixes the gauge. Step 1 initialises by chaining the most confident
pairs from the anchor (a maximum spanning tree); Step 2 (re-solving eq. 14 around the current
poses) is the caller's: run the calibrator again and call `consensus` again.
The emitted relative poses T_a_b = T_w_a^-1 T_w_b are consistent around every cycle.
"""

from __future__ import annotations

import heapq
from dataclasses import replace

import numpy as np

from frontend_model.types import ConsensusResult, RelativePose


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SE(2) a * b for (x, y, theta) arrays."""
    c, s = np.cos(a[2]), np.sin(a[2])
    th = (a[2] + b[2] + np.pi) % (2 * np.pi) - np.pi
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], th])


def inverse(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def _edges(pairs: list[RelativePose]) -> dict[str, list[tuple[str, np.ndarray, float]]]:
    """agent -> [(neighbour j, T_j_agent, weight)] in both directions."""
    out: dict[str, list[tuple[str, np.ndarray, float]]] = {}
    for p in pairs:
        w = max(float(p.confidence), 1e-9)
        out.setdefault(p.agent_b, []).append((p.agent_a, np.asarray(p.T_a_b, float), w))
        out.setdefault(p.agent_a, []).append((p.agent_b, inverse(np.asarray(p.T_a_b, float)), w))
    return out


def _spanning_tree_init(edges: dict, anchor: str) -> dict[str, np.ndarray]:
    """Step 1: chain the most confident pairs outward from the anchor (Prim's algorithm)."""
    poses = {anchor: np.zeros(3)}
    heap: list[tuple[float, str, str, tuple[float, ...]]] = []  # (-w, new agent, from, T_from_new)

    def push(src: str) -> None:
        for dst, T_dst_src, w in edges.get(src, []):
            if dst not in poses:
                heapq.heappush(heap, (-w, dst, src, tuple(inverse(T_dst_src))))

    push(anchor)
    while heap:
        _, new, src, T_src_new = heapq.heappop(heap)
        if new in poses:
            continue
        poses[new] = compose(poses[src], np.asarray(T_src_new))
        push(new)
    return poses


def consensus(
    pairs: list[RelativePose],
    *,
    anchor: str | None = None,
    max_iters: int = 100,
    tol: float = 1e-6,
) -> ConsensusResult:
    """Eq. (15) on the pairs' graph; agents not connected to the anchor are left out."""
    if not pairs:
        return ConsensusResult({}, [], 0, True)
    anchor = pairs[0].agent_a if anchor is None else anchor
    edges = _edges(pairs)
    poses = _spanning_tree_init(edges, anchor)
    converged, it = False, 0
    while it < max_iters:
        it += 1
        new = {anchor: poses[anchor]}
        for i in poses:
            if i == anchor:
                continue
            props = [(compose(poses[j], T), w) for j, T, w in edges[i] if j in poses]
            P = np.array([p for p, _ in props])  # (n, 3)
            w = np.array([w for _, w in props])
            w = w / w.sum()
            heading = np.arctan2(w @ np.sin(P[:, 2]), w @ np.cos(P[:, 2]))
            new[i] = np.array([w @ P[:, 0], w @ P[:, 1], heading])
        step = max(
            max(np.abs(new[i][:2] - poses[i][:2]).max(), abs(_wrap(new[i][2] - poses[i][2])))
            for i in poses
        )
        poses = new
        if step < tol:
            converged = True
            break
    relative = [
        replace(
            p,
            T_a_b=compose(inverse(poses[p.agent_a]), poses[p.agent_b]),
            provenance=p.provenance + "+consensus",
        )
        for p in pairs
        if p.agent_a in poses and p.agent_b in poses
    ]
    return ConsensusResult(poses, relative, it, converged)


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)
