"""A structured tet block (6 tets per cube, positively oriented) for the tests."""

import numpy as np


def block(nx=4, ny=2, nz=2, size=(0.04, 0.02, 0.02)):
    xs, ys, zs = (np.linspace(0, s, m + 1) for s, m in zip(size, (nx, ny, nz)))
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    TV = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    idx = np.arange(len(TV)).reshape(nx + 1, ny + 1, nz + 1)
    T = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                c = [idx[i + a, j + b, k + d] for a in (0, 1) for b in (0, 1) for d in (0, 1)]
                # Kuhn subdivision of the cube along the 0-7 diagonal
                v0, v7 = c[0], c[7]
                for p in ((1, 3), (1, 5), (2, 3), (2, 6), (4, 5), (4, 6)):
                    T.append([v0, c[p[0]], c[p[1]], v7])
    TT = np.array(T, np.int64)
    a, b, cc, d = (TV[TT[:, i]] for i in range(4))
    vol = np.einsum("ij,ij->i", b - a, np.cross(cc - a, d - a))
    TT[vol < 0] = TT[vol < 0][:, [0, 2, 1, 3]]
    return TV, TT
