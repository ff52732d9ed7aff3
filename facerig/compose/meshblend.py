"""Geometry integration: decoded region vertices -> the full head mesh, every frame (paper §5.2).

Each region model (eyes, mouth) decodes the positions of its own vertices only.  The paper integrates
them in two steps, and so does :class:`GeometryBlender`:

1. **Fit the head's deformation basis** to all regions jointly: the weights ``w`` minimise
   ``sum_r ||(v0 + B w)[idx_r] - c_r||^2 + lambda ||w||^2``, and ``v_fit = v0 + B w`` moves the whole
   head coherently (a jaw drop in the basis drops the chin too).
2. **Laplacian blending** of what the basis cannot explain: the region vertices are set to their decoded
   positions exactly (hard constraints), the vertices beyond a blending band stay at ``v_fit``, and the
   vertices in between keep ``v_fit``'s Laplacian coordinates, ``L x = L v_fit`` on their rows.

Both steps are linear in the decoded positions and their matrices depend only on the head, so the
constructor precomputes and factorises everything once and :meth:`GeometryBlender.blend` is a few
matrix-vector products and one sparse back-substitution (tens of microseconds for the demo head).

Why a band.  ``L x = L v_fit`` on the free rows means the displacement ``d = x - v_fit`` is *harmonic*
there (``L d = 0``: every free vertex's displacement is a positive weighted average of its neighbours').
If every non-region vertex were free, the only boundary values would be the region residuals
``c_r - v_fit[idx_r]``, and the harmonic extension of a constant residual is that constant everywhere:
a mouth moved 8 mm down that the basis cannot explain would move the whole head 8 mm down.  Anchoring
the vertices farther than ``band`` from every region at ``v_fit`` gives the displacement a second
boundary, value 0, so it fades from the residual at the region's border to zero at the band's outer
edge, smoothly (discrete harmonic: no vertex overshoots its neighbours, and by the maximum principle
no displacement exceeds the largest residual) and locally.

The displacement is continuous at the band's outer edge but not differentiable there (a harmonic
field meets the zero field at a slope); a bi-Laplacian would give a C1 fade at the cost of a second
ring of constraints and a worse-conditioned system, and is not what the paper describes.

The factorisation.  Eliminating the hard constraints leaves a square system on the free vertices only,
``L_FF d_F = -L_FC r``, which :func:`scipy.sparse.linalg.splu` factorises once: the constraints hold
exactly (not approximately, as with heavily weighted soft constraints), and there are no normal
equations, which would square the condition number and fill in more.  ``L_FF`` is not symmetric
(the cotangent rows are normalised by their own vertex's weights), so LU rather than Cholesky; row
scaling does not change the solution, so it is the same as with the symmetric cotangent matrix.

Distances are shortest paths along edges in mesh units, measured on the neutral mesh
(``facerig.geom.laplacian.edge_distance``), so the band means the same physical width on a coarse and on a
dense mesh, unlike a ring count.

Overlapping regions: a vertex that two regions decode is constrained to the *average* of the decoded
positions.  That is what least squares gives (``|x - a|^2 + |x - b|^2`` is smallest at the mean), and
the basis fit of step 1 counts the vertex once per region, so both steps follow the same rule.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from facerig.geom.laplacian import cotangent_laplacian, edge_distance, uniform_laplacian

if TYPE_CHECKING:
    from facerig.head import Head

# The band's default width as a fraction of the neutral mesh's bounding-box diagonal: unit-free (a head
# in metres or in millimetres gets the same band), about 34 mm on a human head (~230 mm diagonal, the
# demo head's), the width of a cheek: wide enough for a jaw drop to fade over several rings of the demo's
# ~9 mm edges, narrow enough that the forehead, ears and back of the head stay at the basis fit.
DEFAULT_BAND_FRACTION = 0.15
# The ridge, relative to the mean eigenvalue of the fit's normal matrix (trace(A^T A) / K).  Relative, so
# neither the mesh's units nor the basis' normalisation change it.  A component that the regions see
# with less than ~1e-4 of the average energy (singular value below 1% of the RMS one) is damped by half
# or more, instead of amplifying decoding noise into parts of the head the regions do not see; a
# component's weight is biased by about ridge * (mean eigenvalue / its own), 1e-4 for a typical one.
DEFAULT_RIDGE = 1e-4
LAPLACIANS = ("cotangent", "uniform")


class GeometryBlender:
    """Turns the decoded region vertices into the full (V, 3) mesh: basis fit, then Laplacian blending.

    ``vertices`` (V, 3) neutral mesh, ``triangles`` (T, 3), ``basis`` (K, V, 3) (K may be 0, or None:
    then ``v_fit = v0``), ``regions`` name -> vertex indices in the order the region model decodes them.
    ``band`` in mesh units (None: ``DEFAULT_BAND_FRACTION`` of the bounding-box diagonal), ``ridge``
    relative (see ``DEFAULT_RIDGE``; 0 gives the minimum-norm least-squares fit), ``laplacian``
    ``"cotangent"`` (eqs. 5-7, built on the neutral mesh) or ``"uniform"``.

    Attributes for inspection: ``band`` (mesh units), ``ridge_lambda`` (the absolute lambda),
    ``distance`` (V,) edge distance from the nearest region vertex, ``constrained``, ``free`` and
    ``anchored`` (sorted vertex ids: region vertices, band vertices solved for, the rest).
    """

    def __init__(
        self,
        vertices: np.ndarray,
        triangles: np.ndarray,
        basis: np.ndarray | None,
        regions: Mapping[str, np.ndarray],
        band: float | None = None,
        ridge: float = DEFAULT_RIDGE,
        laplacian: str = "cotangent",
    ) -> None:
        v0 = np.asarray(vertices, dtype=np.float64)
        if v0.ndim != 2 or v0.shape[1] != 3 or len(v0) == 0:
            raise ValueError(f"vertices must be (V, 3) with V >= 1, got {v0.shape}")
        if not np.isfinite(v0).all():
            raise ValueError("vertices contain NaN or infinity")
        n = len(v0)
        tris = np.asarray(triangles)
        if tris.ndim != 2 or tris.shape[1] != 3 or not np.issubdtype(tris.dtype, np.integer):
            raise ValueError(f"triangles must be integer (T, 3), got {tris.dtype} {tris.shape}")
        if tris.size and (tris.min() < 0 or tris.max() >= n):
            raise ValueError(f"triangles must hold vertex ids in 0..{n - 1}")
        tris = tris.astype(np.int64)
        b = np.zeros((0, n, 3)) if basis is None or np.size(basis) == 0 else np.asarray(basis, np.float64)
        if b.ndim != 3 or b.shape[1:] != (n, 3):
            raise ValueError(f"basis must be (K, {n}, 3), got {b.shape}")
        if not np.isfinite(b).all():
            raise ValueError("basis contains NaN or infinity")
        if laplacian not in LAPLACIANS:
            raise ValueError(f"laplacian must be one of {', '.join(LAPLACIANS)}, got {laplacian!r}")
        if not (np.isfinite(ridge) and ridge >= 0):
            raise ValueError(f"ridge must be a finite number >= 0, got {ridge}")
        if band is None:
            band = DEFAULT_BAND_FRACTION * float(np.linalg.norm(v0.max(0) - v0.min(0)))
        if not (np.isfinite(band) and band > 0):
            raise ValueError(f"band must be a positive distance in mesh units, got {band}")

        names: list[str] = []
        index: dict[str, np.ndarray] = {}
        for name, ids in regions.items():
            arr = np.asarray(ids)
            if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
                raise ValueError(f"region {name!r}: vertex indices must be a 1-D integer array, got "
                                 f"{arr.dtype} {arr.shape}")
            if arr.size == 0:
                raise ValueError(f"region {name!r} has no vertices")
            arr = arr.astype(np.int64)  # a copy, made read-only below
            if arr.min() < 0 or arr.max() >= n:
                raise ValueError(f"region {name!r}: vertex indices must lie in 0..{n - 1}")
            if len(np.unique(arr)) != len(arr):
                raise ValueError(f"region {name!r}: a vertex index appears twice")
            arr.setflags(write=False)
            names.append(str(name))
            index[str(name)] = arr
        self.names: tuple[str, ...] = tuple(names)
        self.region_indices = index
        self._sizes = {name: len(index[name]) for name in names}
        self.n_vertices = n
        self.n_components = len(b)
        self.band = float(band)
        self.ridge = float(ridge)
        self.laplacian = laplacian

        self.vertices = v0
        self._basis = b.reshape(len(b), 3 * n)  # (K, 3V)
        rows = np.concatenate([index[name] for name in names]) if names else np.zeros(0, np.int64)
        self._rows = rows
        self._v0_rows = v0[rows]

        # Step 1: w = P (c - v0[rows]), P the ridge pseudo-inverse of the basis restricted to the region
        # rows (each region's rows, so a shared vertex counts once per region, as in the cost).
        k = self.n_components
        a = b[:, rows].reshape(k, 3 * len(rows)).T  # (3N, K)
        gram = a.T @ a
        self.ridge_lambda = float(ridge * np.trace(gram) / k) if k else 0.0
        if k == 0:
            self._pinv = np.zeros((0, a.shape[0]))
        elif self.ridge_lambda > 0:
            self._pinv = np.linalg.solve(gram + self.ridge_lambda * np.eye(k), a.T)
        else:
            self._pinv = np.linalg.pinv(a)

        # Constraint values: the average of the decoded positions over the regions sharing a vertex.
        constrained, inverse, count = np.unique(rows, return_inverse=True, return_counts=True)
        self.constrained = constrained
        self._overlap = bool(len(constrained) != len(rows))
        if self._overlap:
            self._average = sp.csr_matrix(
                (1.0 / count[inverse], (inverse, np.arange(len(rows)))), shape=(len(constrained), len(rows))
            )
        else:
            self._order = np.argsort(rows, kind="stable")  # rows[_order] == constrained

        # Step 2: the band, and the square system on the free vertices, factorised once.
        self.distance = edge_distance(v0, tris, constrained) if len(constrained) else np.full(n, np.inf)
        is_con = np.zeros(n, bool)
        is_con[constrained] = True
        is_free = ~is_con & (self.distance < self.band)
        self.free = np.flatnonzero(is_free)
        self.anchored = np.flatnonzero(~is_con & ~is_free)
        lap = (cotangent_laplacian if laplacian == "cotangent" else uniform_laplacian)(v0, tris)
        lap_free = lap[self.free]
        self._lap_fc = sp.csr_matrix(lap_free[:, constrained])
        # Square and non-singular: every free vertex reaches a constrained one through free vertices
        # (its shortest path to the nearest region is shorter than its own distance < band), and the
        # weights are positive, so -L_FF is an irreducibly diagonally dominant M-matrix per component.
        self._lu = spla.splu(sp.csc_matrix(lap_free[:, self.free])) if len(self.free) else None

    @classmethod
    def from_head(cls, head: Head, **kwargs) -> GeometryBlender:
        """A blender for a loaded ``facerig.head.Head`` (its neutral mesh, basis and region vertices)."""
        return cls(head.vertices, head.triangles, head.basis, head.region_vertices, **kwargs)

    # --------------------------------------------------------------------------------------- per frame

    def _stack(self, region_vertices: Mapping[str, np.ndarray], where: str) -> np.ndarray:
        """The decoded positions of all regions as one (N, 3) float64 array, in ``names`` order."""
        if not isinstance(region_vertices, Mapping):
            raise ValueError(f"{where}: expected a dict region name -> (V_r, 3) vertices, "
                             f"got {type(region_vertices).__name__}")
        for name in region_vertices:
            if name not in self._sizes:
                raise ValueError(f"{where}: unknown region {name!r} (this head's regions: "
                                 f"{', '.join(self.names) or 'none'})")
        parts = []
        for name in self.names:
            if name not in region_vertices:
                raise ValueError(f"{where}: region {name!r} is missing (every region must be given: "
                                 f"{', '.join(self.names)})")
            c = np.asarray(region_vertices[name], dtype=np.float64)
            if c.shape != (self._sizes[name], 3):
                raise ValueError(f"{where}: region {name!r} vertices must be ({self._sizes[name]}, 3), "
                                 f"got {c.shape}")
            parts.append(c)
        stacked = np.concatenate(parts) if parts else np.zeros((0, 3))
        if not np.isfinite(stacked).all():
            bad = next(name for name, c in zip(self.names, parts, strict=True) if not np.isfinite(c).all())
            raise ValueError(f"{where}: region {bad!r} vertices contain NaN or infinity")
        return stacked

    def _weights(self, stacked: np.ndarray) -> np.ndarray:
        return self._pinv @ (stacked - self._v0_rows).ravel()

    def fit_weights(self, region_vertices: Mapping[str, np.ndarray]) -> np.ndarray:
        """(K,) float64 basis weights fitted jointly to all regions (step 1; empty when K = 0)."""
        return self._weights(self._stack(region_vertices, "fit_weights"))

    def shape(self, weights: np.ndarray) -> np.ndarray:
        """(V, 3) float64 ``v0 + B w``: the head as the basis alone would deform it."""
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (self.n_components,):
            raise ValueError(f"weights must be ({self.n_components},), got {w.shape}")
        if self.n_components == 0:
            return self.vertices.copy()
        return self.vertices + (w @ self._basis).reshape(-1, 3)

    def blend(self, region_vertices: Mapping[str, np.ndarray]) -> np.ndarray:
        """(V, 3) float32 full mesh from every region's decoded (V_r, 3) vertices (a dict by name).

        Every region must be given (ValueError naming the missing one): a region that kept "its last
        position" would be state hidden in here, and the caller already holds each region's latest decode.
        """
        stacked = self._stack(region_vertices, "blend")
        out = self.shape(self._weights(stacked))
        target = self._average @ stacked if self._overlap else stacked[self._order]
        if self._lu is not None:
            residual = target - out[self.constrained]
            out[self.free] += self._lu.solve(-(self._lap_fc @ residual))
        out[self.constrained] = target
        return out.astype(np.float32)
