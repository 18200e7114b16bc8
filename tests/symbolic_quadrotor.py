"""An independent derivation of the quadrotor's linearizing terms by symbolic
differentiation (sympy) of the model as written in `docs/model.md`: the reference for the AD Lie
terms in `test_lie.py` and the closed form timed by `experiments/benchmarks/bench_lie.py`."""

import sympy as sp


def symbolic_lie_terms(modules: str = "numpy", cse: bool = True):
    """`fn(x, (m, Ix, Iy, Iz, d, g)) -> [b, Delta]` (nested lists), lambdified for `modules`."""
    X = sp.symbols("x0 y0 z0 psi theta phi u0 v0 w0 p q r zeta xi")
    m, Ix, Iy, Iz, d, g = sp.symbols("m Ix Iy Iz d g", positive=True)
    x0, y0, z0, psi, th, ph, u0, v0, w0, p, q, r, ze, xi = X
    S, C, T = sp.sin, sp.cos, sp.tan
    M = sp.Matrix(
        [[0, S(ph) / C(th), C(ph) / C(th)], [0, C(ph), -S(ph)], [1, S(ph) * T(th), C(ph) * T(th)]]
    )
    eta = M * sp.Matrix([p, q, r])
    acc = sp.Matrix(
        [
            -(C(ph) * C(psi) * S(th) + S(ph) * S(psi)) * ze / m,
            -(C(ph) * S(th) * S(psi) - C(psi) * S(ph)) * ze / m,
            g - C(th) * C(ph) * ze / m,
        ]
    )
    J = sp.diag(Ix, Iy, Iz)
    w = sp.Matrix([p, q, r])
    wd = J.inv() * (-w.cross(J * w))
    f = sp.Matrix([u0, v0, w0, *eta, *acc, *wd, xi, 0])
    G = sp.zeros(14, 4)
    G[13, 0], G[9, 1], G[10, 2], G[11, 3] = 1, d / Ix, d / Iy, 1 / Iz
    xv = sp.Matrix(X)

    def lie(expr, field):
        return (sp.Matrix([expr]).jacobian(xv) * field)[0]

    b, D = [], []
    for hi, ri in zip([x0, y0, z0, psi], [4, 4, 4, 2], strict=True):
        e = hi
        for _ in range(ri - 1):
            e = lie(e, f)
        b.append(lie(e, f))
        D.append([lie(e, G[:, j]) for j in range(4)])
    return sp.lambdify([X, (m, Ix, Iy, Iz, d, g)], [b, D], modules=modules, cse=cse)
