"""Segmentation of an unlabelled cloud into surface patches: planes, spheres, cylinders, cones.

Model-driven region growing seeded by local fits (in the spirit of Schnabel et al.'s Efficient
RANSAC, with the connected-component step done on a k-nearest-neighbour graph):

1. Normals (given, or by PCA of neighbours), a noise estimate σ (mm) from the PCA residuals of
   small and of large neighbourhoods (real sensor noise is correlated: a few points see only
   part of it), and the normals' own typical error, which widens the normal tolerance.
2. Rounds: from a few seed points among the unassigned, fit each surface type to the seed's
   neighbourhood, score each candidate by its compatible support near the seed (distance ≤ 3σ,
   normal within ``max_normal_deg``, connected to the seed; a round's seeds are fitted and
   scored together), take the simplest type within 10 % of the best score; grow the best
   candidate over the graph from its seed, refit it by least squares
   (robust, :class:`fitting.Model`) and regrow until its support is stable; choose its type by BIC
   at the patch's effective number of samples (:mod:`fitting.type_selection`); accept it when it
   holds ``min_points``.
3. Patches that are mostly the edge band of larger surfaces (points kept out of their faces by
   normals blurred at the edge) are dissolved; adjacent patches of the same type that one
   surface explains as well are merged; ids ``S0``,
   ``S1`` ... by decreasing size (the same cloud gives the same ids every run: the seeds come from
   a fixed random stream). Points no patch explains (platter, fixtures, noise) keep label −1.
4. Where σ is more than ``NOISE_OVER_SURFACES`` times the RMS of the surfaces found (a small
   part with no flat region as large as the large neighbourhoods: their planes measured its
   curvature), the cloud is segmented again at that RMS, and a note says so.

A warm start (``earlier``: the same cloud before its last views) grows the earlier surfaces
first, seeded where they were, keeps their order and detects new ones in what they leave.

Clouds above ``working_points`` are segmented on a fixed subsample; every point is then assigned
to the surface of its nearest subsample neighbour if it lies within 3σ of it (the neighbours are
looked up on a second thread while the surfaces are found, as are the normals' eigenproblems
where the normals are estimated). Millimetres; the frame of the points given.
"""

from __future__ import annotations

import itertools
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .errors import FitError
from .initial import estimate_normals, neighbourhood_normals, neighbourhood_scatter, quick_fit
from .model import Model
from .primitives import PRIMITIVES
from .type_selection import (PLANE_GAIN, PREFERENCE, choose, fit_types, is_crease,
                             one_explains_both, simplest_close)

__all__ = ["SegmentationSettings", "Patch", "Adjacency", "Segmentation", "segment", "stray_labels"]

_KINDS = ("plane", "sphere", "cylinder", "cone")
MAX_SURFACE_VARIATION = 0.1   # median local surface variation above which there is no surface
SURE_MARGIN = 1.25            # how far a curved fit could beat 16-point planes' noise, at most
# The cloud's σ (its spread about 400-point planes, :func:`_estimate_noise`) against the RMS of
# the surfaces found in it (the median over their points): 0.82-1.12 on the sim's library parts,
# 0.34-0.69 on the real scans (their surfaces keep the sensors' bends); 2.4 and 3.5 on a 46 mm
# hexagonal part and a 30 mm turned one (cylinder, cone, sphere of 8 mm), where no 400 points
# lie flat and the planes measured the part's curvature. Past this the surfaces' RMS is the
# noise, and the cloud is segmented again at it.
NOISE_OVER_SURFACES = 2.0


@dataclass
class SegmentationSettings:
    """Knobs of :func:`segment` (mm, degrees).

    noise_mm : σ of the points about their surfaces; None estimates it from the cloud.
    distance_sigmas : a point belongs to a surface within this many σ.
    max_normal_deg : ... and with its normal within this angle of the surface's, or within
        ``normal_sigmas`` times the cloud's typical normal error where that is larger (normals
        from a few neighbours stray 8° on the simulated station and a Kinect-class table, 13°
        on a RealSense box face at 2 m, whose depth is terraced by quantisation).
    min_points : smallest patch kept (on the working subsample).
    neighbours : k of the k-nearest-neighbour graph.
    seeds_per_round : seed points tried for each new surface.
    working_points : clouds larger than this are segmented on a subsample of this size.
    seed : the random stream of seeds (fixed: same cloud, same result).
    max_spread_sigmas : a surface's own robust spread may reach this many σ. σ comes from
        neighbourhoods of at most a few hundred points, and correlated sensor noise bends a
        whole face: on a real Kinect-class table the face spreads 1.56 mm about its plane,
        against a σ of 0.91 mm (0.61 mm from 16 points alone).
    """

    noise_mm: float | None = None
    distance_sigmas: float = 3.0
    max_normal_deg: float = 25.0
    normal_sigmas: float = 3.0
    min_points: int = 150
    neighbours: int = 10
    seeds_per_round: int = 12
    working_points: int = 60_000
    seed: int = 0
    max_spread_sigmas: float = 3.0


@dataclass
class Patch:
    """One surface found: id, type, fitted parameter vector (input frame), member indices into
    the input cloud, RMS distance (mm)."""

    id: str
    kind: str
    theta: np.ndarray
    indices: np.ndarray
    rms: float

    @property
    def primitive(self):
        return PRIMITIVES[self.kind].from_vector(self.theta)


@dataclass
class Adjacency:
    """Two patches that meet: how many of the smaller one's points lie within a few point
    spacings of the larger (``edges``), and where they meet (``contact``: sample of contact
    points along the seam, mm; ``curve``: the analytic intersection where it is a line, for two
    planes)."""

    surfaces: tuple[str, str]
    edges: int
    contact: np.ndarray
    curve: dict | None = None

    def to_dict(self) -> dict:
        out = {"surfaces": list(self.surfaces), "edges": self.edges,
               "contact_centroid": self.contact.mean(axis=0).tolist(),
               "contact_points": self.contact.tolist()}
        if self.curve:
            out["curve"] = self.curve
        return out


@dataclass
class Segmentation:
    """Labels (n,) per input point (−1 unassigned), the patches in id order, their adjacency,
    the noise σ used (mm) and the time taken (s)."""

    labels: np.ndarray
    patches: list[Patch]
    adjacency: list[Adjacency]
    noise_mm: float
    seconds: float
    notes: list[str] = field(default_factory=list)
    carried: dict[str, str] = field(default_factory=dict)   # earlier id → id now (warm start)

    def patch(self, sid: str) -> Patch:
        return next(p for p in self.patches if p.id == sid)


def _on_other_core(function, *args, **kwargs) -> Future:
    """``function(*args, **kwargs)`` started on a thread of its own (numpy's and scipy's large
    array work there lets go of the interpreter); its result is taken from the future."""
    pool = ThreadPoolExecutor(max_workers=1)
    future = pool.submit(function, *args, **kwargs)
    pool.shutdown(wait=False)                # the work runs on; no more is given to the pool
    return future


class _Graph:
    """The working subsample: points, normals, kNN graph (CSR, symmetric) and a KD-tree. Normals
    not given come from each point's ``normal_k`` nearest (:func:`neighbourhood_normals`), found
    by the graph's own neighbour query, their eigenproblems solved on the other core while the
    graph is built and σ estimated."""

    BULK_FLOOD = 300

    def __init__(self, points, normals, k, normal_k=16):
        self.points = points
        self.tree = cKDTree(points)
        self._normals = normals
        wanted = k + 1 if normals is not None else max(k + 1, normal_k)
        dist, idx = self.tree.query(points, k=wanted, workers=-1)
        if normals is None:
            self._pending = _on_other_core(neighbourhood_normals, points,
                                           idx[:, :min(normal_k, len(points))])
            dist, idx = self._nearest_of(dist, idx, k + 1)
        reach = float(np.median(dist[:, -1]))   # the k-th neighbour: robust to duplicate points
        self.spacing, self.reach = float(np.median(dist[:, 1])), reach
        ok = dist[:, 1:] < 2.5 * reach          # no edges across gaps (separate objects)
        rows = np.repeat(np.arange(len(points)), k)[ok.ravel()]
        cols = idx[:, 1:].ravel()[ok.ravel()]
        a = sp.coo_matrix((np.ones(len(rows), bool), (rows, cols)), shape=(len(points),) * 2)
        self.adj = (a + a.T).tocsr()

    def _nearest_of(self, dist, idx, k):
        """The ``k`` nearest as a query of ``k`` gives them, from a query of more (``dist``,
        ``idx``): the same set where the k-th and the next lie at different distances and the
        point has no twin (the first is then the point itself); the rows with a tie there are
        asked again (a RealSense crop's grid of quantised depths has such ties, and its
        segmentation changed with them)."""
        if dist.shape[1] <= k:
            return dist, idx
        tied = np.flatnonzero((dist[:, k - 1] == dist[:, k]) | (dist[:, 1] == 0.0))
        dist, idx = dist[:, :k].copy(), idx[:, :k].copy()
        if len(tied):
            dist[tied], idx[tied] = self.tree.query(self.points[tied], k=k, workers=-1)
        return dist, idx

    @property
    def normals(self) -> np.ndarray:
        if self._normals is None:
            self._normals = self._pending.result()
        return self._normals

    def flood(self, admit, seeds: np.ndarray) -> np.ndarray:
        """Indices (sorted) of the points connected to any of ``seeds`` through points that
        ``admit`` accepts (a function from an index array to booleans), the admitted seeds among
        them: the connected components of the admitted points that hold a seed, found by
        spreading from the seeds, so that only the points next to the region are tested. A
        region that passes ``BULK_FLOOD`` points is found from every point tested at once
        instead (:meth:`_flood_all`), at a cost that does not grow with how many steps of the
        graph the region spans: on the flange at 10⁶ points the regions of 300-6000 points took
        144 ms so, 299 ms step by step."""
        seen = np.zeros(len(self.points), bool)
        front = np.unique(seeds)
        seen[front] = True
        front = front[admit(front)]
        members = [front]
        count = len(front)
        while len(front):
            if count > self.BULK_FLOOD:
                return self._flood_all(admit, seeds)
            near = self.neighbours_of(front)
            near = near[~seen[near]]
            seen[near] = True
            front = near[admit(near)]
            members.append(front)
            count += len(front)
        return np.sort(np.concatenate(members))

    def _edge_slots(self, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where the edges of ``nodes`` sit in the graph's CSR arrays, and how many each has."""
        starts, counts = self.adj.indptr[nodes], np.diff(self.adj.indptr)[nodes]
        at = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        return at, counts

    def neighbours_of(self, nodes: np.ndarray) -> np.ndarray:
        """The distinct points (sorted) joined by an edge to any of ``nodes``."""
        return np.unique(self.adj.indices[self._edge_slots(nodes)[0]])

    def local_edges(self, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The edges among ``nodes`` (distinct, sorted indices): (rows, cols) as positions in
        ``nodes`` (what ``adj[nodes][:, nodes]`` holds, without scipy's cost per slice)."""
        at, counts = self._edge_slots(nodes)
        position = np.full(len(self.points), -1)
        position[nodes] = np.arange(len(nodes))
        cols = position[self.adj.indices[at]]
        rows = np.repeat(np.arange(len(nodes)), counts)
        keep = cols >= 0
        return rows[keep], cols[keep]

    def components_among(self, nodes: np.ndarray) -> np.ndarray:
        """The connected component of each of ``nodes`` (distinct, sorted indices) in the graph
        kept among them: a label per node."""
        rows, cols = self.local_edges(nodes)
        indptr = np.zeros(len(nodes) + 1, np.int64)            # the rows come in order: CSR as
        np.cumsum(np.bincount(rows, minlength=len(nodes)), out=indptr[1:])   # it stands
        kept = sp.csr_matrix((np.ones(len(cols), bool), cols, indptr), shape=(len(nodes),) * 2)
        return connected_components(kept, directed=False)[1]

    def _flood_all(self, admit, seeds: np.ndarray) -> np.ndarray:
        """:meth:`flood`'s region from every point tested at once: the components of the graph
        among the admitted points that hold an admitted seed."""
        ok = admit(np.arange(len(self.points)))
        nodes = np.flatnonzero(ok)
        label = self.components_among(nodes)
        seeds = np.unique(seeds)
        held = np.zeros(label.max() + 1, bool)
        held[label[np.searchsorted(nodes, seeds[ok[seeds]])]] = True
        return nodes[held[label]]


def _estimate_noise(points, tree, k=16, surface_k=400, samples=300) -> tuple[float, float]:
    """σ (mm) of the points about their surfaces, and the surface variation λ₀/(λ₀+λ₁+λ₂)
    (0 on a surface, 1/3 for a volume of noise; median over neighbourhoods of ``k``).

    σ is the larger of two estimates: the median smallest PCA eigenvalue of neighbourhoods of
    ``k`` points, and the robust spread (1.4826·MAD) about a plane through ``surface_k``
    points, at the lower quartile of sample neighbourhoods (the flat ones: curvature and edges
    only raise it). The first is the noise of independent points; the second takes in noise
    correlated over more than a few points, as real depth sensors have (a RealSense box face
    at 2 m: 1.6 mm from 16 points, 4.1 mm from 400, and the face spreads 5 mm about its plane;
    on the simulated station the two agree to 10 %)."""
    lam = _local_scatter(points, tree, points[:: max(1, len(points) // 5000)], k)
    variation = lam[:, 0] / np.maximum(lam.sum(axis=1), 1e-300)
    local = _local_sigma(lam, k)
    _, nb, normal = _sample_planes(points, tree, surface_k, samples)
    r = np.einsum("nki,ni->nk", nb, normal)
    spread = 1.4826 * np.median(np.abs(r - np.median(r, axis=1, keepdims=True)), axis=1)
    return max(local, float(np.percentile(spread, 25))), float(np.median(variation))


def _local_scatter(points, tree, sample, k) -> np.ndarray:
    """Eigenvalues (s, 3), ascending, of the scatter (mm²) of each ``sample`` point's ``k``
    nearest ``points`` about their centroid."""
    _, idx = tree.query(sample, k=k)
    return np.linalg.eigvalsh(neighbourhood_scatter(points, idx)[1] / k)


def _local_sigma(lam: np.ndarray, k: int) -> float:
    """σ (mm) of independent noise from the scatter eigenvalues of neighbourhoods of ``k``
    points (:func:`_local_scatter`): the median smallest, corrected for the plane's 3 dof."""
    return float(np.sqrt(np.median(lam[:, 0]) * k / (k - 3)))


def _sample_planes(points, tree, k, samples):
    """``samples`` neighbourhoods of ``k`` points around fixed random seeds: their indices
    (s, k), their points about their centroids (s, k, 3) and the normal of the plane through
    each (s, 3)."""
    seeds = np.random.default_rng(0).choice(len(points), min(samples, len(points)), replace=False)
    _, idx = tree.query(points[seeds], k=min(k, len(points)))
    nb, scatter = neighbourhood_scatter(points, idx)
    return idx, nb, np.linalg.eigh(scatter)[1][:, :, 0]


def _normal_noise_deg(graph: _Graph, samples: int = 300, k: int = 64) -> float:
    """How far (deg) the points' normals typically stray from their surface: the median over
    sample points of the median angle between the normals of a point's ``k`` neighbours and the
    plane through them."""
    idx, _, plane = _sample_planes(graph.points, graph.tree, k, samples)
    cos = np.abs(np.einsum("nkj,nj->nk", graph.normals[idx], plane))
    return float(np.median(np.median(np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))), axis=1)))


class _Segmenter:
    def __init__(self, graph: _Graph, settings: SegmentationSettings, sigma: float):
        self.g, self.s, self.sigma = graph, settings, sigma
        self.normal_deg = max(settings.max_normal_deg, settings.normal_sigmas * _normal_noise_deg(graph))
        self.cos_max = np.cos(np.radians(self.normal_deg))
        self.rng = np.random.default_rng(settings.seed)
        self.free = np.ones(len(graph.points), bool)
        self.dead_seed = np.zeros(len(graph.points), bool)

    @property
    def eps(self) -> float:
        return self.s.distance_sigmas * self.sigma

    def spread(self, kind, theta, support) -> float:
        """Robust spread (1.4826·MAD, mm) of the support's distances to the surface."""
        r = PRIMITIVES[kind].distance(theta, self.g.points[support])
        return float(1.4826 * np.median(np.abs(r - np.median(r))))

    def band(self, kind, theta, support) -> float:
        """The surface's own inlier band (mm): ``distance_sigmas`` × the robust spread of its
        residuals, kept within [0.5, ``max_spread_sigmas``] × the cloud's σ (noise differs
        between surfaces: one seen square-on by many views is measured better than one seen at
        a slant); None when the spread exceeds that (points that no surface of this type
        explains)."""
        spread = self.spread(kind, theta, support)
        if spread > self.s.max_spread_sigmas * self.sigma:    # edge and corner debris
            return None
        return self.s.distance_sigmas * float(np.clip(spread, 0.5 * self.sigma,
                                                      self.s.max_spread_sigmas * self.sigma))

    def compatible(self, kind, theta, idx, eps=None) -> np.ndarray:
        """Boolean over ``idx``: within ``eps`` (default 3σ) of the surface, normal within the
        angle (for a stack of surfaces (b, dim), over a stack of index sets (b, m)). A single
        surface's normals are computed only where the points are near it."""
        pts = self.g.points[idx]
        eps = self.eps if eps is None else eps
        prim = PRIMITIVES[kind]
        with np.errstate(invalid="ignore"):
            near = np.abs(prim.distance(theta, pts)) <= eps
            if idx.ndim > 1:
                nrm = prim.normals(theta, pts)
                return near & (np.abs(np.einsum("...j,...j->...", nrm, self.g.normals[idx]))
                               >= self.cos_max)
            at = np.flatnonzero(near)
            nrm = prim.normals(theta, pts[at])
            near[at] = np.abs(np.einsum("ij,ij->i", nrm, self.g.normals[idx[at]])) >= self.cos_max
        return near

    def grow(self, kind, theta, seeds, eps=None, within=None) -> np.ndarray:
        """The points compatible with the surface and connected to ``seeds`` through such
        points, among the free ones (or those ``within``, a boolean mask)."""
        within = self.free if within is None else within

        def admit(idx):
            ok = within[idx]
            ok[ok] = self.compatible(kind, theta, idx[ok], eps)
            return ok
        return self.g.flood(admit, seeds)

    def local_candidates(self, seeds: np.ndarray) -> list[list]:
        """Per seed, (score, kind, theta) of each type fitted to the seed's free neighbourhood
        (its 96 nearest free points among its 400 nearest), scored by how many of those 400 are
        compatible with it and connected to the seed through compatible points; empty where
        fewer than 30 are free. All seeds are done together: their fits on a stack
        (:func:`fitting.initial.quick_fit`), their scores as the components of one graph that
        holds each seed's neighbourhood once per type."""
        _, nears = self.g.tree.query(self.g.points[seeds], k=min(400, len(self.free)))
        nears = [near[self.free[near]] for near in nears.reshape(len(seeds), -1)]
        fitted = [j for j, near in enumerate(nears) if len(near) >= 30]
        out = [[] for _ in seeds]
        if not fitted:
            return out
        width = max(len(nears[j]) for j in fitted)
        stack = np.zeros((len(fitted), width), int)    # padding repeats points, and is ignored
        real = np.zeros((len(fitted), width), bool)
        for row, j in enumerate(fitted):
            stack[row] = np.resize(nears[j], width)
            real[row, :len(nears[j])] = True
        fit_width = min(96, width)
        edges = [self.g.local_edges(nears[j]) for j in fitted]
        rows, cols, found = [], [], []
        for kind in _KINDS:
            thetas = self.local_fit(kind, stack[:, :fit_width], valid=real[:, :fit_width])
            ok_rows = [row for row, theta in enumerate(thetas) if theta is not None]
            if not ok_rows:
                continue
            ok = self.compatible(kind, np.stack([thetas[row] for row in ok_rows]),
                                 stack[ok_rows]) & real[ok_rows]
            for compatible, row in zip(ok, ok_rows):
                offset = len(found) * width
                e_rows, e_cols = edges[row]
                keep = compatible[e_rows] & compatible[e_cols]
                rows.append(e_rows[keep] + offset)
                cols.append(e_cols[keep] + offset)
                found.append((row, kind, thetas[row], compatible))
        if not found:
            return out
        nodes = len(found) * width
        graph = sp.coo_matrix((np.ones(sum(map(len, rows)), bool),
                               (np.concatenate(rows), np.concatenate(cols))), shape=(nodes, nodes))
        _, label = connected_components(graph.tocsr(), directed=False)
        sizes = np.bincount(label, minlength=nodes)
        for k, (row, kind, theta, compatible) in enumerate(found):
            j = fitted[row]
            at = np.flatnonzero(nears[j] == seeds[j])
            score = int(sizes[label[k * width + at[0]]]) if len(at) and compatible[at[0]] else 0
            out[j].append((score, kind, theta))          # in the order of the types
        return out

    def local_fit(self, kind, idx, budget=4000, valid=None):
        """A robust fit of ``kind`` to the points ``idx`` (an even subsample of at most
        ``budget``), or None; for a stack of index sets (b, m) with the rows that count in each
        (``valid``, b × m), a list of b such fits, made together."""
        single = idx.ndim == 1
        idx = np.atleast_2d(idx)
        valid = np.ones(idx.shape, bool) if valid is None else valid
        fits = [None] * len(idx)
        enough = valid.sum(axis=1) >= 2 * PRIMITIVES[kind].dim
        if enough.any():
            pick = np.linspace(0, idx.shape[1] - 1, min(budget, idx.shape[1])).astype(int)
            sets = idx[enough][:, pick]
            try:
                thetas = quick_fit(kind, self.g.points[sets], self.g.normals[sets],
                                   valid=valid[enough][:, pick])
                for k, theta in zip(np.flatnonzero(enough), thetas):
                    fits[k] = theta if np.all(np.isfinite(theta)) else None
            except (np.linalg.LinAlgError, ValueError):
                pass
        return fits[0] if single else fits

    def refine(self, kind, theta, support, seeds):
        """Least-squares refit on the support and regrow, until the support settles."""
        for _ in range(5):
            theta = self.local_fit(kind, support)
            if theta is None:
                return None
            eps = self.band(kind, theta, support)
            if eps is None:
                return None
            grown = self.grow(kind, theta, seeds, eps)
            if len(grown) == 0:
                return None
            changed = len(np.setxor1d(grown, support, assume_unique=True))
            support = grown
            if changed <= 0.01 * len(support):
                break
        return kind, theta, support, eps

    def drop_debris(self, found: list) -> list[int]:
        """Dissolve patches made of the edges of larger ones: a patch most of whose points lie
        within a larger surface's band, next to that surface's points, is the seam where
        blurred normals kept points out of their faces (a cone fitted into a box corner), not a
        surface of its own. Returns the indices (into ``found``, in order) of the patches kept."""
        order = sorted(range(len(found)), key=lambda k: -len(found[k][2]))
        trees = {k: cKDTree(self.g.points[found[k][2]]) for k in order[:-1]}   # (the smallest:
        keep = []                                                              # never asked)
        for rank, k in enumerate(order):
            pts = self.g.points[found[k][2]]
            covered = np.zeros(len(pts), bool)
            for j in order[:rank]:
                kind, theta, _, eps = found[j]
                near = np.flatnonzero(np.abs(PRIMITIVES[kind].distance(theta, pts)) <= eps)
                # of the points within its band, those next to its points
                covered[near] |= np.isfinite(trees[j].query(
                    pts[near], distance_upper_bound=3 * self.g.reach)[0])
            if covered.mean() <= 0.5:
                keep.append(k)
            else:
                self.free[found[k][2]] = True
        return sorted(keep)

    def kill(self, seed, grown=None):
        """A seed that found nothing: neither it nor its nearest neighbours are tried again, nor
        the points of ``grown``, the support it grew that its type choice then refused (seeds
        among them grow the same support again: on a RealSense box crop 17 of 24 refused
        supports lay within earlier ones)."""
        _, near = self.g.tree.query(self.g.points[seed], k=min(16, len(self.free)))
        self.dead_seed[near] = True
        if grown is not None:
            self.dead_seed[grown] = True

    def next_patch(self):
        """The best surface among this round's seeds, refined, or None when none is big enough."""
        free_seeds = np.flatnonzero(self.free & ~self.dead_seed)
        if len(free_seeds) < self.s.min_points:
            return None
        seeds = self.rng.choice(free_seeds, min(self.s.seeds_per_round, len(free_seeds)), replace=False)
        candidates = []
        for seed, local in zip(seeds, self.local_candidates(seeds)):
            if not local:
                self.kill(seed)
                continue
            best = max(sc for sc, _, _ in local)
            # the preferred type that explains nearly as much as the best
            sc, kind, theta = min((c for c in local if c[0] >= 0.9 * best),
                                  key=lambda c: PREFERENCE.index(c[1]))
            candidates.append((sc, int(seed), kind, theta, local))
        candidates.sort(key=lambda c: -c[0])
        for sc, seed, kind, theta, local in candidates:
            grown = []
            curved = [(k, t) for c, k, t in local if k != "plane" and c >= 0.5 * sc]
            for lsc, lkind, ltheta in local:       # every type that explains enough near the seed
                if lsc < 0.5 * sc:
                    continue
                support = self.grow(lkind, ltheta, np.array([seed]))
                if len(support) < self.s.min_points:
                    continue
                refined = self.refine(lkind, ltheta, support, np.array([seed]))
                if refined is None or len(refined[2]) < self.s.min_points:
                    continue
                if lkind == "plane" and self.surely_flat(*refined[1:3]) \
                        and not self.reaches_past(*refined[1:3], curved):
                    # no curved type would be chosen over it here or by the type choice:
                    # the curved types' refits are not made (on a large face, 0.1-0.3 s)
                    return refined
                grown.append(refined)
            if not grown:
                self.kill(seed)
                continue
            # among the types whose grown support is nearly the largest, the tightest fit, unless
            # a type preferred to it is within 10 % of its spread (then the most preferred such)
            most = max(len(g[2]) for g in grown)
            close = {g[0]: g for g in grown if len(g[2]) >= 0.9 * most}
            spreads = {kind: self.spread(*g[:3]) for kind, g in close.items()}
            chosen = close[simplest_close(spreads)]
            typed = self.retype(*chosen, seed=seed)
            if typed is None:
                self.kill(seed, chosen[2])
                continue
            return typed
        return "retry"

    def retype(self, kind, theta, support, eps, seed):
        """Choose the type on the support (:func:`fitting.type_selection.choose`); regrow with
        the winner if it changed. The winner stands even where it holds fewer points (a cone
        bent over a box's corner holds more than the face's plane): the points it leaves go
        back to the free ones. None when the winner cannot be grown into a surface there (the
        support was more than one surface: other seeds will find them), or is curved where two
        planes explain the support as well (:func:`fitting.type_selection.is_crease`: a
        cylinder laid round a box's edge; seeds on either side will find its faces). A plane
        here is not :meth:`surely_flat` (:meth:`next_patch` takes those as they are)."""
        pts, nrm = self.g.points[support], self.g.normals[support]
        fits = fit_types(pts, nrm)
        best = choose(fits) if fits else kind
        if best != "plane" and best in fits and is_crease(fits[best], pts, nrm):
            return None
        if best == kind:
            return kind, theta, support, eps
        theta_best = self.local_fit(best, support)
        refined = None if theta_best is None else self.refine(best, theta_best, support,
                                                               np.array([seed]))
        if refined is None or len(refined[2]) < self.s.min_points:
            return None
        return refined

    def surely_flat(self, theta, support) -> bool:
        """Whether the plane ``theta`` of ``support`` wins the type choice whatever the curved
        fits give: its spread is at most ``PLANE_GAIN / SURE_MARGIN`` times the noise of
        independent points there (of 16-point planes on the support), and no smooth surface of
        a few parameters fits the points much closer than that noise, so no curved type can be
        ``PLANE_GAIN`` times tighter. (On the sim library, the demo's cloud and 8 real scans,
        every plane candidate within 3.2 times its noise, 66 of 76, stayed a plane in the full
        choice.) The choice's four fits cost 0.1-0.3 s on a large face."""
        pts = self.g.points[support]
        k = min(16, len(pts))
        sample = pts[np.linspace(0, len(pts) - 1, min(200, len(pts))).astype(int)]
        noise = _local_sigma(_local_scatter(pts, cKDTree(pts), sample, k), k)
        return self.spread("plane", theta, support) <= PLANE_GAIN / SURE_MARGIN * noise

    def reaches_past(self, theta, support, curved) -> bool:
        """Whether one of the ``curved`` surfaces ((kind, theta): the seed's local fits) reaches
        past the plane ``theta``'s ``support``: it is compatible with more than 5 % of the free
        points next to the support, counting those the plane is not compatible with. Only such
        a surface can grow larger than a flat plane (a plane along a countersink's cone holds a
        strip of it, where the cone grows round; on a box face the curved fits end where the
        plane does)."""
        inside = np.zeros(len(self.free), bool)
        inside[support] = True
        border = self.g.neighbours_of(support)
        border = border[self.free[border] & ~inside[border]]
        if not len(border):
            return False
        plane = self.compatible("plane", theta, border)
        return any((self.compatible(kind, t, border) & ~plane).mean() > 0.05 for kind, t in curved)

    def accept(self, kind, theta, support, eps):
        self.free[support] = False

    def detect(self, found: list, progress=None) -> list:
        """Add surfaces found among the free points until rounds of seeds stop finding any, or
        none can be left: a surface grows from its seed through free points, so it needs a
        connected set of ``min_points`` free points that holds a seed still to be tried (on the
        flange's 10⁶ points, the last 10 of 24 rounds had none)."""
        misses, parts = 0, None
        while misses < 5:
            result = self.next_patch()
            if result is None:
                break
            if result == "retry":
                misses += 1
                parts = self.free_components() if parts is None else parts   # until an accept
                if not self.room_left(*parts):
                    break
                continue
            misses, parts = 0, None
            self.accept(*result)
            found.append(list(result))
            if progress:
                progress(len(found))
        return found

    def free_components(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The free points, the label of the connected set of free points each is in, and the
        sets' sizes."""
        free = np.flatnonzero(self.free)
        label = self.g.components_among(free)
        return free, label, np.bincount(label)

    def room_left(self, free, label, sizes) -> bool:
        """Whether a connected set of free points (:meth:`free_components`) holds
        ``min_points`` and a seed still to be tried."""
        return bool((sizes[label[~self.dead_seed[free]]] >= self.s.min_points).any())

    def resume(self, earlier_points: np.ndarray, earlier: "Segmentation") -> tuple[list, list]:
        """Grow the surfaces of an earlier segmentation of (most of) this cloud first, in their
        order: each is seeded by the points whose nearest earlier point it held, then refitted
        and regrown until its support settles. Returns the surfaces that still hold
        ``min_points`` and their earlier ids."""
        dist, nearest = cKDTree(earlier_points).query(self.g.points)
        was = np.where(dist <= 2.0 * self.g.reach, earlier.labels[nearest], -1)
        found, origin = [], []
        for k, patch in enumerate(earlier.patches):
            seeds = np.flatnonzero((was == k) & self.free)
            if len(seeds) < self.s.min_points:
                continue
            refined = self.refine(patch.kind, np.asarray(patch.theta, float), seeds, seeds)
            if refined is None or len(refined[2]) < self.s.min_points:
                continue
            self.accept(*refined)
            found.append(list(refined))
            origin.append(patch.id)
        return found, origin

    def reclaim(self, found: list) -> list:
        """Undo the greedy order's mistakes: largest first, each surface takes the compatible
        points connected to it that smaller patches hold; a patch left below ``min_points``
        dissolves (its points go free), the others are refitted."""
        n = len(self.free)
        owner = np.full(n, -1)
        for k, (_, _, support, _) in enumerate(found):
            owner[support] = k
        size = np.array([len(f[2]) for f in found] + [0])      # index −1: free
        for k in np.argsort(-size[:-1], kind="stable"):
            kind, theta, _, eps = found[k]
            if not (owner == k).any():
                continue
            allowed = (owner == -1) | (size[owner] < size[k]) | (owner == k)
            owner[self.grow(kind, theta, np.flatnonzero(owner == k), eps, within=allowed)] = k
        kept = []
        for k, (kind, theta, _, eps) in enumerate(found):
            support = np.flatnonzero(owner == k)
            if len(support) < self.s.min_points:
                continue
            if len(support) != size[k]:
                theta = self.local_fit(kind, support)
                if theta is None:
                    continue
            kept.append([kind, theta, support, eps])
        self.free[:] = True
        for _, _, support, _ in kept:
            self.free[support] = False
        self.dead_seed[:] = False
        return kept


def segment(points: np.ndarray, normals: np.ndarray | None = None,
            settings: SegmentationSettings | None = None, progress=None,
            earlier: tuple[np.ndarray, Segmentation] | None = None) -> Segmentation:
    """Segment ``points`` (n, 3, mm) into surface patches (see the module docstring).

    ``normals`` (n, 3), if given, need not be oriented. ``progress``: optional callable taking the
    number of surfaces found so far (for a progress bar). ``earlier``: (points, segmentation) of
    an earlier state of this cloud (a scan before its last views): its surfaces are grown first
    and keep their order, new ones are detected in what they leave, and ``carried`` maps the
    earlier ids to the new ones (a warm start: the model grows as the scan does). Raises
    :class:`FitError` for an empty or all-invalid cloud; a cloud with no surface in it (noise
    only) gives no patches.
    """
    start = time.perf_counter()
    settings = settings or SegmentationSettings()
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise FitError(f"the cloud has shape {points.shape}, not (n, 3): one x, y, z row per point")
    if len(points) == 0:
        raise FitError("the cloud is empty: nothing to segment (check the file or the crop)")
    valid = np.isfinite(points).all(axis=1)
    if normals is not None:
        normals = np.asarray(normals, dtype=float)
        valid &= np.isfinite(normals).all(axis=1) & (np.linalg.norm(normals, axis=1) > 0.5)
    if not valid.any():
        raise FitError(f"all {len(points)} points are NaN or infinite: the cloud holds no "
                       "measurement (invalid depth everywhere?)")
    notes = []
    if not valid.all():
        notes.append(f"{int((~valid).sum())} points with NaN/infinite coordinates or normals ignored")
    labels = np.full(len(points), -1, np.int64)
    usable = np.flatnonzero(valid)
    measured = points if len(usable) == len(points) else points[usable]   # (no copy of 24 MB)
    if len(usable) < settings.min_points:
        notes.append(f"only {len(usable)} valid points, fewer than min_points = "
                     f"{settings.min_points}: no surface can be found")
        return Segmentation(labels, [], [], float("nan"), time.perf_counter() - start, notes)
    work = np.sort(_working_sample(usable, settings))
    wpts = points[work]
    graph = _Graph(wpts, None if normals is None else normals[work], settings.neighbours,
                   settings.neighbours + 6)
    sigma, variation = _estimate_noise(wpts, graph.tree)
    sigma = settings.noise_mm if settings.noise_mm is not None else max(sigma, 1e-6)
    if variation > MAX_SURFACE_VARIATION:
        notes.append(f"the points do not lie on surfaces (local surface variation "
                     f"{variation:.2f}, a surface gives < {MAX_SURFACE_VARIATION}): noise only?")
        return Segmentation(labels, [], [], sigma, time.perf_counter() - start, notes)
    nearest = None                               # the working points are the cloud
    if len(work) < len(usable):
        # each point's nearest working point, looked up on the other core while the surfaces are
        # found (a KD-tree query lets go of the interpreter): at 10⁶ points 0.8 s, not waited for
        nearest = _on_other_core(graph.tree.query, measured, workers=1)
    seg = _Segmenter(graph, settings, sigma)
    if earlier is None:
        found = seg.detect([], progress)
        found = seg.reclaim(found)
        found = seg.detect(found, progress)      # in the points the reclaiming freed
        origin = [None] * len(found)
    else:
        found, origin = seg.resume(*earlier)
        found = seg.detect(found, progress)      # new surfaces, in what the earlier ones leave
        origin += [None] * (len(found) - len(origin))
    # the seams between faces are not surfaces (in a warm start too: new views add edge points)
    kept = seg.drop_debris(found)
    found, origin = [found[k] for k in kept], [origin[k] for k in kept]
    work_labels = np.full(len(work), -1)
    for k, (_, _, support, _) in enumerate(found):
        work_labels[support] = k
    if earlier is None:
        found, work_labels = _merge_patches(found, work_labels, graph, seg)
        # order by size (stable ids: the same cloud gives the same ids)
        order = sorted(range(len(found)), key=lambda k: (-len(found[k][2]), found[k][0]))
    else:
        order = list(range(len(found)))          # the earlier surfaces first, in their order
    remap = np.full(len(found) + 1, -1)
    remap[order] = np.arange(len(order))
    work_labels = remap[work_labels]
    found = [found[k] for k in order]
    nearest = np.arange(len(usable)) if nearest is None else nearest.result()[1]
    labels[usable], kept = _assign_all(measured, work_labels[nearest], found)
    patches = [Patch(f"S{k}", kind, np.asarray(theta), usable[members], rms)
               for k, ((kind, theta, _, _), (members, rms)) in enumerate(zip(found, kept))]
    adjacency = _adjacency(graph, work_labels, patches)
    carried = {origin[k]: f"S{i}" for i, k in enumerate(order) if origin[k] is not None}
    surfaces_noise = _surfaces_noise(patches)
    if settings.noise_mm is None and sigma > NOISE_OVER_SURFACES * surfaces_noise > 0:
        again = segment(points, normals, replace(settings, noise_mm=surfaces_noise), progress,
                        earlier)
        again.notes.insert(0, f"noise σ {sigma:.3f} mm from 400-point planes is "
                              f"{sigma / surfaces_noise:.1f} × the RMS of the surfaces found "
                              f"({surfaces_noise:.3f} mm): the part's curvature, not noise (no "
                              f"flat region that large); segmented again at σ "
                              f"{surfaces_noise:.3f} mm")
        again.seconds = time.perf_counter() - start           # both segmentations
        return again
    return Segmentation(labels, patches, adjacency, float(seg.sigma), time.perf_counter() - start,
                        notes, carried)


def _surfaces_noise(patches: list[Patch]) -> float:
    """The median over the points of the patches of their patch's RMS (mm); 0 without any."""
    if not patches:
        return 0.0
    return float(np.median(np.repeat([p.rms for p in patches], [len(p.indices) for p in patches])))


def stray_labels(points: np.ndarray, labels: np.ndarray,
                 settings: SegmentationSettings | None = None
                 ) -> tuple[float, list[tuple[int, int, float]]]:
    """Which labels of a labelled cloud are not one surface each: what a data set's labels per
    object (a tabletop scene's boxes and cans, each its faces together) are, and surface labels
    are not. ``points`` (n, 3, mm), ``labels`` (n,), −1 unassigned.

    Returns σ (mm), the noise :func:`segment` estimates (on a subsample of ``working_points``),
    and (label, points, spread mm) for each label of at least ``min_points`` points of which
    no surface type holds 90 % within ``distance_sigmas`` × ``max_spread_sigmas`` σ (9σ: the
    band a surface spreading as much as segmentation allows would still fill): the spread is
    the 90th percentile of the distances to the closest type's surface (a quick fit on at most
    2000 of the label's points)."""
    settings = settings or SegmentationSettings()
    sample = points[_working_sample(np.arange(len(points)), settings)]
    sigma = max(_estimate_noise(sample, cKDTree(sample))[0], 1e-6)
    limit = settings.distance_sigmas * settings.max_spread_sigmas * sigma
    stray = []
    order = np.argsort(labels, kind="stable")            # each label's points, in one sort
    values, starts, counts = np.unique(labels[order], return_index=True, return_counts=True)
    for label, start, count in zip(values, starts, counts):
        if label < 0 or count < settings.min_points:
            continue
        fit_on = points[order[start + np.linspace(0, count - 1, min(2000, count)).astype(int)]]
        spread, normals = np.inf, None
        for kind in _KINDS:                     # a plane first: the usual case, and the cheapest
            if kind != "plane" and normals is None:
                normals = estimate_normals(fit_on)
            with np.errstate(all="ignore"):
                theta = quick_fit(kind, fit_on, normals)
            if np.all(np.isfinite(theta)):
                r = np.abs(PRIMITIVES[kind].distance(theta, fit_on))
                spread = min(spread, float(np.percentile(r, 90)))
            if spread <= limit:
                break
        if spread > limit:
            stray.append((int(label), int(count), spread))
    return sigma, stray


def _working_sample(indices: np.ndarray, settings: SegmentationSettings) -> np.ndarray:
    """``indices`` (of the points that can be segmented), or a random ``working_points`` of them
    (the fixed stream of ``settings.seed``) where there are more."""
    if len(indices) <= settings.working_points:
        return indices
    return np.random.default_rng(settings.seed).choice(indices, settings.working_points,
                                                       replace=False)


def _merge_patches(found, work_labels, graph, seg):
    """Merge adjacent same-type patches that one surface fits as well as two
    (:func:`fitting.type_selection.one_explains_both`)."""
    merged = True
    while merged:
        merged = False
        for a, b in _touching_pairs(graph, work_labels):
            if found[a][0] != found[b][0]:
                continue
            kind = found[a][0]
            union = np.concatenate([found[a][2], found[b][2]])
            pts, nrm = graph.points[union], graph.normals[union]
            joint = fit_types(pts, nrm, (kind,)).get(kind)
            split = [fit_types(graph.points[found[k][2]], graph.normals[found[k][2]], (kind,)).get(kind)
                     for k in (a, b)]
            if joint is None or None in split or not one_explains_both(joint, *split):
                continue
            model = Model(trim_sigma=3.0)
            model.add_surface("p", kind, pts, nrm)
            theta = model.surface("p").to_vector()
            found[a] = [kind, theta, union, max(found[a][3], found[b][3])]
            work_labels[found[b][2]] = a
            found[b] = None
            merged = True
            break
        if merged:
            keep = [k for k, f in enumerate(found) if f is not None]
            remap = np.full(len(found) + 1, -1)
            remap[keep] = np.arange(len(keep))
            work_labels = remap[work_labels]
            found = [found[k] for k in keep]
    return found, work_labels


def _touching_pairs(graph, work_labels, min_edges=3):
    """(a, b, edges) for label pairs joined by at least ``min_edges`` graph edges, most first."""
    coo = graph.adj.tocoo()
    la, lb = work_labels[coo.row], work_labels[coo.col]
    keep = (la >= 0) & (lb >= 0) & (la < lb)
    if not keep.any():
        return []
    pairs, counts = np.unique(np.column_stack([la[keep], lb[keep]]), axis=0, return_counts=True)
    order = np.argsort(-counts, kind="stable")
    return [(int(pairs[i, 0]), int(pairs[i, 1])) for i in order if counts[i] >= min_edges]


def _assign_all(points, labels, found):
    """Label of every point: its nearest working point's surface (``labels``), if within its
    band; and each surface's points so labelled (indices into ``points``) with their RMS
    distance to it (mm)."""
    kept = []
    for k, (kind, theta, _, eps) in enumerate(found):
        members = np.flatnonzero(labels == k)
        r = PRIMITIVES[kind].distance(theta, points[members])
        far = np.abs(r) > eps
        labels[members[far]] = -1
        kept.append((members[~far], float(np.sqrt(np.mean(r[~far] ** 2)))))
    return labels, kept


def _adjacency(graph, work_labels, patches, samples=32) -> list[Adjacency]:
    """Pairs of patches that come within a few point spacings of each other (the band of
    unassigned points along a sharp edge included), with where they meet."""
    reach = 3.0 * graph.reach
    members = [np.flatnonzero(work_labels == k) for k in range(len(patches))]
    trees = [cKDTree(graph.points[m]) if len(m) else None for m in members]
    out = []
    for a, b in itertools.combinations(range(len(patches)), 2):
        if trees[a] is None or trees[b] is None:
            continue
        few, many = (a, b) if len(members[a]) <= len(members[b]) else (b, a)   # fewer queries
        dist, nearest = trees[many].query(graph.points[members[few]], distance_upper_bound=reach)
        close = np.isfinite(dist)
        if close.sum() < 3:
            continue
        contact = 0.5 * (graph.points[members[few][close]]
                         + graph.points[members[many][nearest[close]]])
        seam = np.linalg.svd(contact - contact.mean(0), full_matrices=False)[2][0]   # its direction
        order = np.argsort(contact @ seam)
        contact = contact[order][np.linspace(0, close.sum() - 1, min(samples, close.sum())).astype(int)]
        pa, pb = patches[a], patches[b]
        curve = _plane_plane_line(pa.theta, pb.theta, contact) \
            if pa.kind == pb.kind == "plane" else None
        out.append(Adjacency((pa.id, pb.id), int(close.sum()), contact, curve))
    return out


def _plane_plane_line(ta, tb, contact) -> dict | None:
    """The intersection line of two planes, clipped to the extent of their contact (mm)."""
    na, nb = ta[:3], tb[:3]
    direction = np.cross(na, nb)
    norm = np.linalg.norm(direction)
    if norm < 1e-6:
        return None
    direction /= norm
    a = np.vstack([na, nb, direction])
    centre = contact.mean(axis=0)
    point = np.linalg.solve(a, np.array([ta[3], tb[3], direction @ centre]))
    t = (contact - point) @ direction
    return {"type": "line", "start": (point + t.min() * direction).tolist(),
            "end": (point + t.max() * direction).tolist()}
