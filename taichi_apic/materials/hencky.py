"""St. Venant-Kirchhoff elasticity in Hencky (logarithmic) strain, shared by ``sand`` and ``viscoplastic``.

With F = U Sigma V^T and the Hencky strain eps = log Sigma (principal values),

    psi = mu tr(eps^2) + lambda/2 tr(eps)^2,
    tau = U (2 mu eps + lambda tr(eps) I) U^T        (Kirchhoff stress, tau_i = sigma_i dpsi/dsigma_i),

as in Klar et al. 2016 (their eq. for the "StVK with Hencky strain" energy).  Small-strain
limit: linear elasticity with the same mu and lambda, so the P-wave speed is
sqrt((lambda + 2 mu) / rho), which ``Material.wave_speed`` already gives.

Both return mappings below act on the principal Hencky strains; the log of a singular
value needs |sigma| > 0.  An element with det F <= 0 (inverted, or flattened to a singular
value 0) has no finite log strain: ``principal_strain`` takes log max(|sigma|, SIGMA_FLOOR)
so that everything stays finite, and the models count such return mappings in their
``events`` (the run guard names them, ``guard.py``).
"""
import taichi as ti

SIGMA_FLOOR = 1e-6     # |sigma| below this is read as this (log = -13.8) so tau stays finite


@ti.func
def svd2(F, real: ti.template()):
    """F = U diag(s1, s2) V^T for 2 x 2 F, s1 >= s2 >= 0 (U a reflection where det F < 0).

    Taichi 1.7's 2D ``ti.svd`` treats the polar factor S as diagonal wherever |S_01| < 1e-5
    (an absolute threshold), which loses strains below about 1e-5 (its U diag V^T missed a
    near-isotropic F by 2e-6 in f64).  This is the same construction, polar decomposition
    then one exact Jacobi rotation of the symmetric S, with the rotation skipped only where
    S_01 is exactly 0."""
    R, S = ti.polar_decompose(F, real)
    c, s = real(1.0), real(0.0)
    s1, s2 = S[0, 0], S[1, 1]
    if S[0, 1] != 0:
        tau = real(0.5) * (S[0, 0] - S[1, 1])
        # w = sqrt(tau^2 + S_01^2) scaled by the larger term, so that a tiny S_01 (a nearly
        # isotropic F: S_01^2 underflows in f32 below 1e-19) cannot make w = 0 and t = S_01 / 0
        m = ti.max(ti.abs(tau), ti.abs(S[0, 1]))
        w = m * ti.sqrt((tau / m) ** 2 + (S[0, 1] / m) ** 2)
        t = S[0, 1] / (tau + w) if tau > 0 else S[0, 1] / (tau - w)
        c = 1.0 / ti.sqrt(t * t + 1.0)
        s = -t * c
        s1 = c * c * S[0, 0] - 2.0 * c * s * S[0, 1] + s * s * S[1, 1]
        s2 = s * s * S[0, 0] + 2.0 * c * s * S[0, 1] + c * c * S[1, 1]
    V = ti.Matrix([[c, s], [-s, c]], real)
    if s1 < s2:
        s1, s2 = s2, s1
        V = ti.Matrix([[-s, c], [-c, -s]], real)
    return R @ V, ti.Matrix([[s1, 0.0], [0.0, s2]], real), V


# the permutation matrices that swap columns i and j of a 3 x 3 matrix
_SWAP = {(i, j): [[1.0 if (r == c and r not in (i, j)) or {r, c} == {i, j} else 0.0 for c in range(3)]
                  for r in range(3)] for i, j in ((0, 1), (0, 2), (1, 2))}
JACOBI_SWEEPS = 8       # cyclic Jacobi sweeps of svd3 (quadratic convergence: 5 reach f64 round-off)


@ti.func
def svd3(F, real: ti.template()):
    """F = U diag(s) V^T for 3 x 3 F, s1 >= s2 >= |s3|, U and V rotations (s3 < 0 where det F < 0).

    Taichi 1.7's 3D ``ti.svd`` (Sifakis' fixed-sweep algorithm) misses a near-isotropic F by
    up to 2e-10 in f64 whatever its sweep count, which is most of a small elastic strain's
    deviator.  Here: cyclic Jacobi on F^T F gives V (exact rotations, to round-off), then the
    columns of F V, largest first, are orthogonalised (Gram-Schmidt, u3 = u1 x u2), which
    gives U and the singular values from F itself rather than from square roots of F^T F."""
    A = F.transpose() @ F
    V = ti.Matrix.identity(real, 3)
    for _sweep in range(JACOBI_SWEEPS):
        for pq in ti.static(((0, 1), (0, 2), (1, 2))):
            p, q = ti.static(pq[0], pq[1])
            if A[p, q] != 0:
                theta = (A[q, q] - A[p, p]) / (2.0 * A[p, q])
                t = 1.0 / (ti.abs(theta) + ti.sqrt(theta * theta + 1.0))
                if theta < 0:
                    t = -t
                c = 1.0 / ti.sqrt(t * t + 1.0)
                s = t * c
                J = ti.Matrix.identity(real, 3)
                J[p, p] = c
                J[q, q] = c
                J[p, q] = s
                J[q, p] = -s
                A = J.transpose() @ A @ J
                V = V @ J
    # eigenvalues of F^T F in decreasing order, V's columns with them
    lam = ti.Vector([A[0, 0], A[1, 1], A[2, 2]])
    # (whole-matrix products, not element swaps: Taichi 1.7 lost an element-wise column flip of V
    # made after element-wise swaps in another branch)
    for ij in ti.static(((0, 1), (0, 2), (1, 2))):
        i, j = ti.static(ij[0], ij[1])
        if lam[j] > lam[i]:
            lam[i], lam[j] = lam[j], lam[i]
            V = V @ ti.Matrix(ti.static(_SWAP[ij]), real)
    if V.determinant() < 0:
        V = V @ ti.Matrix([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]], real)
    B = F @ V
    b1 = ti.Vector([B[0, 0], B[1, 0], B[2, 0]])
    b2 = ti.Vector([B[0, 1], B[1, 1], B[2, 1]])
    b3 = ti.Vector([B[0, 2], B[1, 2], B[2, 2]])
    s1 = b1.norm()
    u1 = ti.Vector([real(1.0), 0.0, 0.0])
    if s1 > 0:
        u1 = b1 / s1
    r2 = b2 - u1.dot(b2) * u1
    s2 = r2.norm()
    u2 = ti.Vector([real(0.0), 0.0, 0.0])
    # below a few ulps of s1, r2 is rounding error (it may point along u1): rank <= 1, and any
    # unit vector orthogonal to u1 will do
    if s2 > real(1e-15 if ti.static(real == ti.f64) else 1e-6) * s1:
        u2 = r2 / s2
    else:
        e = ti.Vector([real(1.0), 0.0, 0.0]) if ti.abs(u1[0]) < 0.9 else ti.Vector([real(0.0), 1.0, 0.0])
        w = e - u1.dot(e) * u1
        u2 = w / w.norm()
        s2 = u2.dot(b2)
    u3 = u1.cross(u2)
    s3 = u3.dot(b3)
    U = ti.Matrix.cols([u1, u2, u3])
    return U, ti.Matrix([[s1, 0.0, 0.0], [0.0, s2, 0.0], [0.0, 0.0, s3]], real), V


@ti.func
def principal_strain(F, dim: ti.template(), real: ti.template()):
    """(U, sigma, V, eps): F = U diag(sigma) V^T and eps_i = log max(|sigma_i|, SIGMA_FLOOR).

    The SVD returns a reflection U (2D) or a negative sigma_3 (3D) for det F < 0; the strain reads |sigma| and the caller keeps the sign when it rebuilds F."""
    U, S, V = ti.Matrix.identity(real, dim), ti.Matrix.identity(real, dim), ti.Matrix.identity(real, dim)
    if ti.static(dim == 2):
        U, S, V = svd2(F, real)
    else:
        U, S, V = svd3(F, real)
    sig = ti.Vector([S[d, d] for d in ti.static(range(dim))])
    eps = ti.Vector([ti.log(ti.max(ti.abs(S[d, d]), real(SIGMA_FLOOR))) for d in ti.static(range(dim))])
    return U, sig, V, eps


@ti.func
def rebuild(U, sig, V, eps_new, dim: ti.template(), real: ti.template()):
    """U diag(+-exp(eps_new)) V^T, the sign of each old singular value kept."""
    S = ti.Matrix.zero(real, dim, dim)
    for d in ti.static(range(dim)):
        e = ti.exp(eps_new[d])
        S[d, d] = -e if sig[d] < 0 else e
    return U @ S @ V.transpose()


@ti.func
def hencky_tau(F, mu, lam, dim: ti.template(), real: ti.template()):
    """tau = U (2 mu eps + lam tr(eps) I) U^T (see the module docstring)."""
    U, sig, V, eps = principal_strain(F, dim, real)
    tr = eps.sum()
    D = ti.Matrix.zero(real, dim, dim)
    for d in ti.static(range(dim)):
        D[d, d] = 2.0 * mu * eps[d] + lam * tr
    return U @ D @ U.transpose()


@ti.func
def hencky_energy(F, mu, lam, dim: ti.template(), real: ti.template()):
    """mu sum eps_i^2 + lam/2 (sum eps_i)^2."""
    U, sig, V, eps = principal_strain(F, dim, real)
    tr = eps.sum()
    return mu * eps.dot(eps) + 0.5 * lam * tr * tr


class HenckyElastic:
    """The elastic hooks sand and paste share: St. Venant-Kirchhoff in Hencky strain with the
    model's ``mu`` and ``lam`` (its ``plasticity`` is its own)."""

    @ti.func
    def kirchhoff(self, F, J, Jp, C, row=0):
        return hencky_tau(F, self.mu.get(row), self.lam.get(row), self.dim, self.real)

    @ti.func
    def energy(self, F, J, Jp, row=0):
        return hencky_energy(F, self.mu.get(row), self.lam.get(row), self.dim, self.real)

