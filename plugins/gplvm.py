"""The ``gplvm`` region model: a Gaussian process latent variable model (Lawrence 2005), the paper's
non-linear baseline (§6, 2-D latent space).

Data.  As in the ``pca`` model, one frame is the joint vector ``y = [flattened patch, flattened
vertices * w]``, centred over the training frames; ``w`` (``geometry_weight``) gives texture and scaled
geometry the same total variance by default.

Model.  The D output dimensions are independent draws of one GP over the latent points ``X`` (N, q)
with an RBF kernel plus white noise::

    k(x, x') = s_f^2 exp(-|x - x'|^2 / (2 l^2)) + s_n^2 [x = x']

``fit`` minimises the negative log marginal likelihood plus a unit Gaussian prior on ``X``::

    L = D/2 log|K| + 1/2 tr(K^-1 Y Y^T) + 1/2 |X|^2

over ``X`` and the three kernel parameters with L-BFGS (scipy), starting from PCA.  ``Y`` enters only
through the N x N Gram matrix ``Y Y^T`` (the kernel trick): forming it costs O(N^2 D) once, and every
iteration then costs O(N^3) whatever the patch size.

Decoder.  The GP posterior mean ``f(x) = k(x, X) K^-1 Y``.  ``Y`` is stored in the basis of its own
principal directions (``basis``, r rows, orthonormal in the weighted space; r keeps ``keep_variance``
of the training variance, at most N), so the model holds ``alpha = K^-1 C`` (N, r) with ``C`` the
training coefficients, and a decode costs O(N r + r D).

Encoder.  ``encode`` projects the input on the basis (O(r D)), then minimises the squared
reconstruction error ``|c - f(z)|^2`` over the 2-D latent with L-BFGS-B inside the bounds, started
from the latents of the training frames nearest to the input (a few starts, the best wins): a few
milliseconds per frame for N of a few hundred.

Whitening.  The learned latents are mapped by a stored affine map ``z = W (x - m)`` to zero mean,
unit variance and uncorrelated axes over the training frames (axis 0 the direction of largest
spread), so -4..+4 means the same as on the other built-in models.  Far from the training latents
the GP reverts to the mean frame.

Size limits.  Memory is a few N x N float64 matrices plus the (N, r) and (r, D) tables (r <= N, D the
joint dimension: N = 1000 frames of a 470x380 mouth patch store about 2 GB in float32 for the basis, so
lower ``keep_variance`` for large patches).  Time per L-BFGS iteration is about 3 N^3 flops plus line
search: on 2 cores N = 184 (a 216-frame clip) fits in about 2 s, N = 1000 takes about 0.5 s per
iteration (about 4 minutes for the default 500), N = 2000 about 8 times that.  ``fit`` therefore uses at
most ``max_points`` frames (default 1000, evenly spaced over the training frames); a few thousand work
given the time, beyond that a sparse GP would be needed.

This module imports numpy only at import time (scipy inside the functions that need it).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
from collections.abc import Iterator
from typing import Any

import numpy as np

from facerig.region_model import RegionModel, TrainingContext, TrainingData, check_training_data

log = logging.getLogger(__name__)

LATENT_BOUND = 4.0  # the paper's preview range; SPEC §2 asks for at least -4..+4
MAX_POINTS = 1000  # frames used by fit at most (O(N^3) per iteration)
MIN_NOISE = 1e-6  # lower bound of the noise variance, relative to the mean per-dimension variance
_CHUNK = 1 << 14  # columns of the data handled at once while forming the Gram matrix
SMALL_N = 1000  # up to this many frames, fit runs BLAS single-threaded (see _single_threaded_blas)


class GPLVMRegionModel(RegionModel):
    """GPLVM over the joint texture + geometry vector; whitened 2-D (or q-D) latents."""

    plugin_name = "gplvm"
    whitened = True

    def __init__(
        self,
        mean_patch: np.ndarray,
        mean_vertices: np.ndarray,
        basis_patch: np.ndarray,
        basis_vertices: np.ndarray,
        train_coeffs: np.ndarray,
        latents: np.ndarray,
        alpha: np.ndarray,
        kernel: np.ndarray,
        whiten_mean: np.ndarray,
        whiten_matrix: np.ndarray,
        geometry_weight: float,
    ) -> None:
        """Build from what :meth:`fit` computes; ValueError names the array at fault.

        ``basis_patch`` (r, H, W, 3) and ``basis_vertices`` (r, V, 3) are the principal directions
        (orthonormal in the weighted space, the vertex part already divided by ``geometry_weight``);
        ``train_coeffs`` (N, r) the training frames in that basis; ``latents`` (N, q) the learned
        (unwhitened) latents; ``alpha`` (N, r) = K^-1 train_coeffs; ``kernel`` = [s_f^2, l^2, s_n^2];
        ``z = whiten_matrix @ (x - whiten_mean)``.
        """
        mean_patch = np.asarray(mean_patch, dtype=np.float32)
        mean_vertices = np.asarray(mean_vertices, dtype=np.float32)
        basis_patch = np.asarray(basis_patch, dtype=np.float32)
        basis_vertices = np.asarray(basis_vertices, dtype=np.float32)
        train_coeffs = np.asarray(train_coeffs, dtype=np.float64)
        latents = np.asarray(latents, dtype=np.float64)
        alpha = np.asarray(alpha, dtype=np.float64)
        kernel = np.asarray(kernel, dtype=np.float64).reshape(-1)
        whiten_mean = np.asarray(whiten_mean, dtype=np.float64).reshape(-1)
        whiten_matrix = np.asarray(whiten_matrix, dtype=np.float64)
        if mean_patch.ndim != 3 or mean_patch.shape[-1] != 3 or 0 in mean_patch.shape:
            raise ValueError(f"mean_patch: expected shape (H, W, 3), got {mean_patch.shape}")
        if mean_vertices.ndim != 2 or mean_vertices.shape[-1] != 3:
            raise ValueError(f"mean_vertices: expected shape (V, 3), got {mean_vertices.shape}")
        if basis_patch.ndim != 4 or basis_patch.shape[1:] != mean_patch.shape or len(basis_patch) < 1:
            raise ValueError(f"basis_patch: expected shape (r, {', '.join(map(str, mean_patch.shape))}), "
                             f"got {basis_patch.shape}")
        r = len(basis_patch)
        if basis_vertices.shape != (r, *mean_vertices.shape):
            raise ValueError(f"basis_vertices: expected shape ({r}, {mean_vertices.shape[0]}, 3), "
                             f"got {basis_vertices.shape}")
        if latents.ndim != 2 or latents.shape[0] < 2 or latents.shape[1] < 1:
            raise ValueError(f"latents: expected shape (N >= 2, q), got {latents.shape}")
        n, q = latents.shape
        if train_coeffs.shape != (n, r):
            raise ValueError(f"train_coeffs: expected shape ({n}, {r}), got {train_coeffs.shape}")
        if alpha.shape != (n, r):
            raise ValueError(f"alpha: expected shape ({n}, {r}), got {alpha.shape}")
        if kernel.shape != (3,) or not np.all(kernel > 0):
            raise ValueError(f"kernel: expected 3 positive numbers [variance, lengthscale^2, noise], got {kernel}")
        if whiten_mean.shape != (q,):
            raise ValueError(f"whiten_mean: expected shape ({q},), got {whiten_mean.shape}")
        if whiten_matrix.shape != (q, q) or np.linalg.cond(whiten_matrix) > 1e12:
            raise ValueError(f"whiten_matrix: expected an invertible ({q}, {q}) matrix, got {whiten_matrix.shape}")
        if not (np.isfinite(geometry_weight) and geometry_weight > 0):
            raise ValueError(f"geometry_weight: must be a positive finite number, got {geometry_weight!r}")
        for name, arr in (("mean_patch", mean_patch), ("mean_vertices", mean_vertices),
                          ("basis_patch", basis_patch), ("basis_vertices", basis_vertices),
                          ("train_coeffs", train_coeffs), ("latents", latents), ("alpha", alpha),
                          ("whiten_mean", whiten_mean), ("whiten_matrix", whiten_matrix)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: contains NaN or infinity")

        self.latent_dim = q
        self.latent_bounds = np.tile(np.float32([-LATENT_BOUND, LATENT_BOUND]), (q, 1))
        self.patch_shape = (int(mean_patch.shape[0]), int(mean_patch.shape[1]))
        self.vertex_count = int(mean_vertices.shape[0])
        self.geometry_weight = float(geometry_weight)
        self.mean_patch, self.mean_vertices = mean_patch, mean_vertices
        self.basis_patch, self.basis_vertices = basis_patch, basis_vertices
        self.train_coeffs, self.latents, self.alpha = train_coeffs, latents, alpha
        self.kernel = kernel
        self.whiten_mean, self.whiten_matrix = whiten_mean, whiten_matrix
        self._unwhiten = np.linalg.inv(whiten_matrix)
        self._bp = basis_patch.reshape(r, -1)
        self._bv = basis_vertices.reshape(r, -1)
        self._train_z = (latents - whiten_mean) @ whiten_matrix.T  # whitened training latents

    @property
    def training_latents(self) -> np.ndarray:
        """(N, q) whitened latents of the frames the model was fitted on."""
        return self._train_z.astype(np.float32)

    @property
    def rank(self) -> int:
        return len(self.basis_patch)

    # -- fitting ------------------------------------------------------------------------------------
    @classmethod
    def from_training(cls, data: TrainingData, ctx: TrainingContext) -> GPLVMRegionModel:
        """``facerig train``: :meth:`fit` with its defaults (the paper's 2-D latent space), in one step."""
        return cls.fit(data.float_patches(), data.vertices)

    @classmethod
    def fit(
        cls,
        patches: np.ndarray,
        vertices: np.ndarray,
        latent_dim: int = 2,
        geometry_weight: float | None = None,
        max_iterations: int = 500,
        max_points: int = MAX_POINTS,
        keep_variance: float = 0.99999,
    ) -> GPLVMRegionModel:
        """Fit on ``(N, H, W, 3)`` patches in [0, 1] and their ``(N, V, 3)`` region vertices.

        ``max_iterations`` bounds the L-BFGS iterations; ``max_points`` the frames used (evenly spaced
        when there are more); ``keep_variance`` the share of the training variance the stored basis
        keeps.  Deterministic: the same data give the same model.
        """
        from scipy import linalg, optimize

        patches = np.asarray(patches)
        vertices = np.asarray(vertices)
        n = check_training_data(patches, vertices)
        if max_points < 3:
            raise ValueError(f"max_points: must be at least 3, got {max_points}")
        if n > max_points:
            keep = np.unique(np.linspace(0, n - 1, max_points).round().astype(int))
            patches, vertices, n = patches[keep], vertices[keep], len(keep)
        if not 1 <= latent_dim < n:
            raise ValueError(f"latent_dim: must be between 1 and N - 1 = {n - 1}, got {latent_dim}")
        if not 0.0 < keep_variance <= 1.0:
            raise ValueError(f"keep_variance: must lie in (0, 1], got {keep_variance}")
        tex = patches.reshape(n, -1)
        geo = np.asarray(vertices, dtype=np.float64).reshape(n, -1)
        if not (np.all(np.isfinite(tex)) and np.all(np.isfinite(geo))):
            raise ValueError("patches/vertices: contain NaN or infinity")
        mean_tex = tex.mean(0, dtype=np.float64)
        mean_geo = geo.mean(0)
        geo_c = geo - mean_geo

        # The Gram matrix of the weighted, centred data, texture columns a chunk at a time.
        gram_tex = np.zeros((n, n))
        for s in range(0, tex.shape[1], _CHUNK):
            block = tex[:, s : s + _CHUNK].astype(np.float64) - mean_tex[s : s + _CHUNK]
            gram_tex += block @ block.T
        gram_geo = geo_c @ geo_c.T
        if geometry_weight is None:
            tv, gv = float(np.trace(gram_tex)), float(np.trace(gram_geo))
            w = float(np.sqrt(tv / gv)) if tv > 0 and gv > 0 else 1.0
        else:
            w = float(geometry_weight)
        if not (np.isfinite(w) and w > 0):
            raise ValueError(f"geometry_weight: must be a positive finite number, got {geometry_weight!r}")
        gram = gram_tex + w**2 * gram_geo
        d = tex.shape[1] + geo.shape[1]
        total = float(np.trace(gram))
        if total <= 0:
            raise ValueError("patches/vertices: all training frames are identical")

        # Principal directions of the data from the Gram matrix: the stored basis and coefficients.
        eigvals, eigvecs = np.linalg.eigh(gram)
        order = np.argsort(eigvals)[::-1]
        eigvals, eigvecs = np.maximum(eigvals[order], 0.0), eigvecs[:, order]
        positive = eigvals > 1e-12 * eigvals[0]
        cum = np.cumsum(eigvals) / eigvals.sum()
        r = int(min(np.searchsorted(cum, keep_variance) + 1, positive.sum()))
        r = max(r, latent_dim)
        if eigvals[latent_dim - 1] <= 1e-12 * eigvals[0]:
            raise ValueError(f"patches/vertices: the training data has rank {int(positive.sum())} < latent_dim {latent_dim}")
        lam, vec = eigvals[:r], eigvecs[:, :r]
        coeffs = vec * np.sqrt(lam)  # (N, r): the frames in the orthonormal basis
        proj = vec / np.sqrt(lam)  # basis rows = proj^T @ centred data
        basis_tex = np.empty((r, tex.shape[1]), np.float32)
        for s in range(0, tex.shape[1], _CHUNK):
            block = tex[:, s : s + _CHUNK].astype(np.float64) - mean_tex[s : s + _CHUNK]
            basis_tex[:, s : s + _CHUNK] = proj.T @ block
        basis_geo = (proj.T @ geo_c) * w  # in the weighted space

        # The GP on data scaled to unit mean variance per dimension (the mean prediction does not
        # depend on that scale, but the initial kernel parameters do).
        scale2 = total / (n * d)
        s_mat = gram / scale2
        q = latent_dim
        x0 = eigvecs[:, :q] * np.sqrt(n)  # PCA scores, unit variance per axis
        theta0 = np.concatenate([x0.ravel(), np.log([1.0, 1.0, 0.1])])
        bounds = [(None, None)] * (n * q) + [(np.log(1e-6), np.log(1e6)), (np.log(1e-4), np.log(1e4)),
                                             (np.log(MIN_NOISE), np.log(1e3))]
        eye = np.eye(n)

        def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
            x = theta[: n * q].reshape(n, q)
            sf2, l2, sn2 = np.exp(theta[n * q :])
            d2 = _sqdist(x, x)
            kr = sf2 * np.exp(-0.5 * d2 / l2)
            k = kr + sn2 * eye
            try:
                chol = linalg.cho_factor(k, lower=True, check_finite=False)
            except linalg.LinAlgError:
                return 1e300, np.zeros_like(theta)
            kinv = linalg.cho_solve(chol, eye, check_finite=False)
            kinv_s = kinv @ s_mat
            logdet = 2.0 * np.sum(np.log(np.diag(chol[0])))
            f = 0.5 * d * logdet + 0.5 * np.trace(kinv_s) + 0.5 * np.sum(x**2)
            g = 0.5 * (d * kinv - kinv_s @ kinv)  # dL/dK
            m = g * kr
            grad_x = (-2.0 / l2) * (m.sum(1)[:, None] * x - m @ x) + x
            grad = np.concatenate([
                grad_x.ravel(),
                [m.sum(), 0.5 * np.sum(m * d2) / l2, sn2 * np.trace(g)],
            ])
            return float(f), grad

        with _single_threaded_blas() if n <= SMALL_N else contextlib.nullcontext():
            res = optimize.minimize(objective, theta0, jac=True, method="L-BFGS-B", bounds=bounds,
                                    options={"maxiter": int(max_iterations), "maxcor": 20})
        log.info("gplvm fit: N=%d D=%d r=%d, %d iterations, -log p = %.6g (%s)", n, d, r, res.nit, res.fun,
                 res.message)
        theta = res.x
        x = theta[: n * q].reshape(n, q)
        sf2, l2, sn2 = np.exp(theta[n * q :])
        k = sf2 * np.exp(-0.5 * _sqdist(x, x) / l2) + sn2 * eye
        alpha = linalg.cho_solve(linalg.cho_factor(k, lower=True), coeffs)

        # Whitening: principal axes of the learned latents, unit variance, deterministic signs
        # (axis k rises with the k-th principal component of the data).
        m = x.mean(0)
        cov = (x - m).T @ (x - m) / n
        ev, evec = np.linalg.eigh(cov)
        o = np.argsort(ev)[::-1]
        ev, evec = np.maximum(ev[o], 1e-300), evec[:, o]
        wmat = evec.T / np.sqrt(ev)[:, None]
        z = (x - m) @ wmat.T
        signs = np.sign(np.sum(z * coeffs[:, :q], axis=0))
        signs[signs == 0] = 1.0
        wmat *= signs[:, None]

        return cls(
            mean_patch=mean_tex.reshape(patches.shape[1:]),
            mean_vertices=mean_geo.reshape(vertices.shape[1:]),
            basis_patch=basis_tex.reshape((r, *patches.shape[1:])),
            basis_vertices=(basis_geo / w).reshape((r, *vertices.shape[1:])),
            train_coeffs=coeffs,
            latents=x,
            alpha=alpha,
            kernel=np.array([sf2, l2, sn2]),
            whiten_mean=m,
            whiten_matrix=wmat,
            geometry_weight=w,
        )

    # -- the GP ---------------------------------------------------------------------------------------
    def _to_x(self, z: np.ndarray) -> np.ndarray:
        return np.asarray(z, dtype=np.float64) @ self._unwhiten.T + self.whiten_mean

    def _k(self, x: np.ndarray) -> np.ndarray:
        sf2, l2, _ = self.kernel
        return sf2 * np.exp(-0.5 * _sqdist(x, self.latents) / l2)

    def predict_coeffs(self, z: np.ndarray) -> np.ndarray:
        """(M, q) whitened latents -> (M, r) posterior-mean coefficients in the stored basis."""
        return self._k(self._to_x(z)) @ self.alpha

    # -- the RegionModel interface --------------------------------------------------------------------
    def decode_batch(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, q) latents -> ((N, H, W, 3) float32 patches in [0, 1], (N, V, 3) float32 vertices)."""
        z = np.asarray(z, dtype=np.float32)
        if z.ndim != 2 or z.shape[1] != self.latent_dim:
            raise ValueError(f"z: expected shape (N, {self.latent_dim}), got {z.shape}")
        c = self.predict_coeffs(z).astype(np.float32)
        patches = (c @ self._bp).reshape(len(z), *self.mean_patch.shape) + self.mean_patch
        verts = (c @ self._bv).reshape(len(z), *self.mean_vertices.shape) + self.mean_vertices
        np.clip(patches, 0.0, 1.0, out=patches)
        return patches, verts

    def project(self, patches: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) patches and (N, V, 3) vertices -> (N, r) coefficients in the stored basis."""
        patches = np.asarray(patches, dtype=np.float32)
        vertices = np.asarray(vertices, dtype=np.float32)
        h, w = self.patch_shape
        if patches.ndim != 4 or patches.shape[1:] != (h, w, 3):
            raise ValueError(f"patch: expected shape ({h}, {w}, 3), got {patches.shape[1:]}")
        if vertices.shape[1:] != (self.vertex_count, 3) or len(vertices) != len(patches):
            raise ValueError(f"vertices: expected shape ({self.vertex_count}, 3), got {vertices.shape[1:]}")
        n = len(patches)
        dp = (patches - self.mean_patch).reshape(n, -1)
        dv = (vertices - self.mean_vertices).reshape(n, -1)
        # float32 products (the basis is stored in float32; a float64 copy would double its memory).
        return (dp @ self._bp.T).astype(np.float64) + self.geometry_weight**2 * (dv @ self._bv.T).astype(np.float64)

    def encode(self, patch: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """(H, W, 3) patch and (V, 3) vertices -> (q,) latent that best reconstructs them."""
        return self.encode_batch(np.asarray(patch)[None], np.asarray(vertices)[None])[0]

    def encode_batch(self, patches: np.ndarray, vertices: np.ndarray, starts: int = 3) -> np.ndarray:
        """(N, H, W, 3) patches and (N, V, 3) vertices -> (N, q) latents (one optimisation per frame)."""
        coeffs = self.project(patches, vertices)
        with _single_threaded_blas():
            return np.stack([self._encode_coeffs(c, starts) for c in coeffs]).astype(np.float32)

    def _encode_coeffs(self, c: np.ndarray, starts: int) -> np.ndarray:
        from scipy import optimize

        if not np.all(np.isfinite(c)):
            raise ValueError("patch/vertices: contain NaN or infinity")
        sf2, l2, _ = self.kernel
        norm = 1.0 / max(float(c @ c), 1e-12)
        lo, hi = self.latent_bounds[:, 0].astype(np.float64), self.latent_bounds[:, 1].astype(np.float64)

        def objective(z: np.ndarray) -> tuple[float, np.ndarray]:
            x = z @ self._unwhiten.T + self.whiten_mean
            diff = x[None, :] - self.latents  # (N, q)
            k = sf2 * np.exp(-0.5 * np.sum(diff**2, axis=1) / l2)  # (N,)
            res = k @ self.alpha - c
            dk = 2.0 * (self.alpha @ res) * k  # dE/dk_j * k_j
            grad_x = -(dk @ diff) / l2
            return float(res @ res) * norm, (grad_x @ self._unwhiten) * norm

        near = np.argsort(np.sum((self.train_coeffs - c) ** 2, axis=1))[: max(1, starts)]
        best_f, best_z = np.inf, np.clip(self._train_z[near[0]], lo, hi)
        for i in near:
            z0 = np.clip(self._train_z[i], lo, hi)
            r = optimize.minimize(objective, z0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi, strict=True)),
                                  options={"maxiter": 100})
            if r.fun < best_f:
                best_f, best_z = r.fun, r.x
        return best_z

    def _config(self) -> dict[str, Any]:
        return {"geometry_weight": self.geometry_weight, "kernel": "rbf+white"}

    def _tensors(self) -> dict[str, np.ndarray]:
        return {
            "mean_patch": self.mean_patch,
            "mean_vertices": self.mean_vertices,
            "basis_patch": self.basis_patch,
            "basis_vertices": self.basis_vertices,
            "train_coeffs": self.train_coeffs,
            "latents": self.latents,
            "alpha": self.alpha,
            "kernel": self.kernel,
            "whiten_mean": self.whiten_mean,
            "whiten_matrix": self.whiten_matrix,
        }

    @classmethod
    def _from_saved(cls, config: dict[str, Any], tensors: dict[str, np.ndarray]) -> GPLVMRegionModel:
        names = ("mean_patch", "mean_vertices", "basis_patch", "basis_vertices", "train_coeffs", "latents",
                 "alpha", "kernel", "whiten_mean", "whiten_matrix")
        for name in names:
            if name not in tensors:
                raise ValueError(f"{name}: missing tensor")
        weight = config.get("geometry_weight")
        if isinstance(weight, bool) or not isinstance(weight, (int, float)):
            raise ValueError(f"geometry_weight: expected a number in config.json, got {weight!r}")
        if config.get("kernel", "rbf+white") != "rbf+white":
            raise ValueError(f"kernel: this version knows 'rbf+white', not {config.get('kernel')!r}")
        return cls(**{name: tensors[name] for name in names}, geometry_weight=float(weight))


def _sqdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M, q), (N, q) -> (M, N) squared Euclidean distances (never negative)."""
    d2 = np.sum(a**2, 1)[:, None] + np.sum(b**2, 1)[None, :] - 2.0 * (a @ b.T)
    return np.maximum(d2, 0.0)


_BLAS_THREAD_FUNCTIONS = (  # (getter, setter) names in the OpenBLAS builds numpy and scipy ship
    ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
    ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
    ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
    ("openblas_get_num_threads", "openblas_set_num_threads"),
)


@contextlib.contextmanager
def _single_threaded_blas() -> Iterator[None]:
    """Run OpenBLAS single-threaded inside the block (best effort; a no-op where it cannot).

    The optimisations here multiply many small matrices.  OpenBLAS's worker threads busy-wait between
    calls, which on a machine whose cores are shared with other work makes them about ten times slower
    than one thread.  Linux only: the loaded libraries are found in /proc/self/maps.
    """
    restore = []
    try:
        with open("/proc/self/maps") as maps:
            paths = sorted({line.split()[-1] for line in maps if "openblas" in line.lower() and ".so" in line})
        for path in paths:
            lib = ctypes.CDLL(path)
            for get_name, set_name in _BLAS_THREAD_FUNCTIONS:
                if hasattr(lib, get_name) and hasattr(lib, set_name):
                    getter, setter = getattr(lib, get_name), getattr(lib, set_name)
                    getter.restype = ctypes.c_int
                    setter.argtypes = [ctypes.c_int]
                    n = int(getter())
                    if n > 1:
                        setter(1)
                        restore.append((setter, n))
                    break
    except (OSError, ValueError, AttributeError):
        pass
    try:
        yield
    finally:
        for setter, n in restore:
            setter(n)
