"""Angle helpers: the 36 heading bins, sensor wedges, coverage scores and separated heading candidates.

Angles are degrees in [0, 360) with 0 = +x (image right) and 90 = +y (image down), as in the reference (docs/protocol.md
§1). Decision (docs/protocol.md §14.6): a bin b stands for the heading at its centre, `10 b + 5` degrees, not its lower
edge, which removes the reference's -5 degree bias; a wedge is the set of bins whose centre lies within +-FoV/2 of a
heading (13 bins for 120 degrees at a bin centre), used alike for visited headings and candidate vectors.
"""

from __future__ import annotations

from typing import overload

import numpy as np

N_BINS = 36
BIN_DEG = 360.0 / N_BINS
BIN_CENTRES_DEG = np.arange(N_BINS) * BIN_DEG + BIN_DEG / 2.0


@overload
def wrap_deg(a: float) -> float: ...
@overload
def wrap_deg(a: np.ndarray) -> np.ndarray: ...
def wrap_deg(a: np.ndarray | float) -> np.ndarray | float:
    """Signed angle difference wrapped to [-180, 180) [deg] (a number gives a numpy float, an array an array)."""
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def bin_of(angle_deg: np.ndarray | float) -> np.ndarray:
    """Bin index of angles [deg]: `floor((a mod 360) / 10)`."""
    return (np.floor((np.asarray(angle_deg) % 360.0) / BIN_DEG).astype(np.int64)) % N_BINS


def bin_centre_deg(b: np.ndarray | int) -> np.ndarray | float:
    """Heading [deg] that bin b stands for (its centre)."""
    return np.asarray(b) * BIN_DEG + BIN_DEG / 2.0


def in_wedge(angles_deg: np.ndarray, heading_deg: float | np.ndarray, fov_deg: float) -> np.ndarray:
    """True where an angle lies within +-fov/2 of the heading (inclusive) [deg]."""
    return np.abs(wrap_deg(np.asarray(angles_deg) - heading_deg)) <= fov_deg / 2.0 + 1e-9


def wedge_bins(heading_deg: float, fov_deg: float) -> np.ndarray:
    """(36,) bool: the bins whose centre lies in the sensor wedge at a heading (circular, without the reference's
    wrap bug: docs/protocol.md §14.7)."""
    return in_wedge(BIN_CENTRES_DEG, heading_deg, fov_deg)


def wedge_table(fov_deg: float) -> np.ndarray:
    """(36, 36) bool: row b is the wedge of a sensor facing bin b's centre."""
    return in_wedge(BIN_CENTRES_DEG[None, :], BIN_CENTRES_DEG[:, None], fov_deg)


def coverage_scores(group_starts: np.ndarray, angles_deg: np.ndarray, n_groups: int, fov_deg: float) -> np.ndarray:
    """Per group (node) and candidate bin, how many of its frontier angles a sensor facing that bin would cover.

    Args:
        group_starts: (G+1,) CSR pointer: angles of group g are `angles_deg[group_starts[g]:group_starts[g+1]]`.
        angles_deg: (P,) bearings from the node to each of its observable frontiers [deg].
        n_groups: G.
        fov_deg: Sensor field of view [deg].

    Returns:
        (G, 36) int64 counts.
    """
    out = np.zeros((n_groups, N_BINS), dtype=np.int64)
    if angles_deg.size == 0:
        return out
    covered = in_wedge(angles_deg[:, None], BIN_CENTRES_DEG[None, :], fov_deg).astype(np.int64)
    counts = np.diff(group_starts)
    nz = np.flatnonzero(counts)
    out[nz] = np.add.reduceat(covered, group_starts[nz], axis=0)
    return out


def separated_top_k(scores: np.ndarray, k: int, min_separation_bins: int) -> np.ndarray:
    """The k best bins of each row with non-maximum suppression; ties go to the lowest bin (docs/protocol.md §14.9).

    A bin closer than `min_separation_bins` (circularly) to an already chosen bin is skipped; if suppression
    leaves nothing, the best remaining bin is taken anyway, so every row gets k bins.

    Args:
        scores: (G, 36) numbers.
        k: Candidates per row.
        min_separation_bins: Circular distance below which bins are suppressed.

    Returns:
        (G, k) int64 bin indices, best first.
    """
    g = scores.shape[0]
    out = np.zeros((g, k), dtype=np.int64)
    if g == 0:
        return out
    s = scores.astype(np.float64)
    suppressed = np.zeros(s.shape, dtype=bool)
    taken = np.zeros(s.shape, dtype=bool)
    bins = np.arange(N_BINS)
    rows = np.arange(g)
    for j in range(k):
        val = np.where(suppressed, s - 1e12, s)
        val[taken] = -np.inf
        best = np.argmax(val, axis=1)
        out[:, j] = best
        taken[rows, best] = True
        d = np.abs(bins[None, :] - best[:, None])
        suppressed |= np.minimum(d, N_BINS - d) < min_separation_bins
    return out
