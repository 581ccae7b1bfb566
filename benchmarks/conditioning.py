"""Conditioning of a pose graph prefix: where a linearised system is (nearly) singular, and in which dimensions.

    python benchmarks/conditioning.py --dataset w10000 --poses 4111
    python benchmarks/conditioning.py --dataset w10000 --poses 4251 --planar-priors

Builds the dataset's Pose3 factors among the first ``--poses`` poses (the replay's anchor prior on the first),
linearises at the chained-odometry initial values and prints the smallest eigenvalues of the Gauss-Newton
Hessian with the poses and tangent dimensions the weakest direction lives on. Written to chase incremental
Cholesky failures: on w10000 lifted to Pose3, iSAM2's Cholesky throws at pose 4110 even with relinearisation off;
there the weakest direction (λ ≈ 7e-10 against a largest diagonal of 1e8) lies entirely in the out-of-plane
dimensions; with ``--planar-priors`` it moves in-plane at pose 4250 (λ ≈ 7e-10), where Pose3 iSAM2 throws again.
"""

from __future__ import annotations

import argparse

import gtsam
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from backend import catalogue
from backend.replay import ANCHOR_SIGMA

DIMS = ["rx", "ry", "rz", "tx", "ty", "tz"]
#: Out-of-plane sigma of a planarity prior, in-plane "infinite": no residual at any planar solution.
PLANAR_PRIOR_SIGMAS = np.array([1.0, 1.0, 1e6, 1e6, 1e6, 1.0])


def prefix_graph(name: str, poses: int, planar_priors: bool, anchor_sigma: float):
    graph = catalogue.load_graph(name)
    key = lambda i: gtsam.symbol("x", i)  # noqa: E731
    factors = gtsam.NonlinearFactorGraph()
    first = graph.indices[0]
    factors.add(gtsam.PriorFactorPose3(key(first), graph.initial[first],
                                       gtsam.noiseModel.Isotropic.Sigma(6, anchor_sigma)))
    for e in graph.edges:
        if e.i < poses and e.j < poses:
            factors.add(gtsam.BetweenFactorPose3(key(e.i), key(e.j), e.T_i_j,
                                                 gtsam.noiseModel.Gaussian.Information(e.information)))
    values = gtsam.Values()
    for i in range(poses):
        values.insert(key(i), graph.initial[i])
        if planar_priors:
            factors.add(gtsam.PriorFactorPose3(key(i), graph.initial[i],
                                               gtsam.noiseModel.Diagonal.Sigmas(PLANAR_PRIOR_SIGMAS)))
    return factors, values


def weakest_directions(factors, values, poses: int, count: int = 3):
    rows, cols, entries = factors.linearize(values).sparseJacobian_()  # 1-based; keys sorted, then b
    rows, cols = rows.astype(int) - 1, cols.astype(int) - 1
    keep = cols < 6 * poses
    jacobian = sp.csr_matrix((entries[keep], (rows[keep], cols[keep])), shape=(rows.max() + 1, 6 * poses))
    hessian = (jacobian.T @ jacobian).tocsc()
    eigenvalues, vectors = sla.eigsh(hessian, k=count, sigma=-1e-6, which="LM")
    return eigenvalues, vectors, float(hessian.diagonal().max())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", default="w10000")
    parser.add_argument("--poses", type=int, required=True, help="use the first N poses")
    parser.add_argument("--planar-priors", action="store_true", help="add a planarity prior to every pose")
    parser.add_argument("--anchor-sigma", type=float, default=ANCHOR_SIGMA)
    args = parser.parse_args(argv)
    factors, values = prefix_graph(args.dataset, args.poses, args.planar_priors, args.anchor_sigma)
    eigenvalues, vectors, largest = weakest_directions(factors, values, args.poses)
    print(f"smallest eigenvalues {eigenvalues} (largest diagonal {largest:.3g})")
    weakest = vectors[:, int(np.argmin(eigenvalues))].reshape(args.poses, 6)
    share = (weakest**2).sum(axis=0)
    print("share of the weakest direction per tangent dimension:",
          {d: round(float(s), 3) for d, s in zip(DIMS, share, strict=True)})
    print("poses it weighs most on:", np.argsort(np.linalg.norm(weakest, axis=1))[-6:][::-1].tolist())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
