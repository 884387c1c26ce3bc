"""Stage 4's status and count edges: 7 / 8 / 9 correspondences around MIN_POINTS (8), the depth limits at
their values (MIN_DEPTH 0.5 m, MAX_DEPTH 200 m: "below" / "beyond" them is a failure, the value itself
is not), NON_FINITE from a real solve, and counts that see only the evaluated classes."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from neurocs import geometry as geo
from neurocs.geometry.pnp import PnPResult
from stage4_localize import localize as L
from stage4_localize import variants as V

P2 = np.array([[7.070493e+02, 0.0, 6.040814e+02, 4.575831e+01],
               [0.0, 7.070493e+02, 1.805066e+02, -3.454157e-01],
               [0.0, 0.0, 1.0, 4.981016e-03]])
_, B = geo.split_p2(P2)


def _exact(n: int, center=(1.0, 1.2, 20.0), yaw: float = 0.4, scale: float = 1.0, seed: int = 0) -> L.Correspondences:
    """n exact correspondences of points on a car-sized object (x scale) at ``center`` with ``yaw``."""
    xo = np.random.default_rng(seed).uniform(-0.5, 0.5, (n, 3)) * np.array([3.9, 1.5, 1.6]) * scale
    xc = geo.obj_to_cam(xo, np.asarray(center, float), yaw) + B
    return L.Correspondences(xo, xc[:, :2] / xc[:, 2:], np.ones(n), np.zeros((n, 2)))


def _solve(corrs, **kw):
    args = dict(max_points=1024, num_proposals=64, points_per_proposal=16, num_iter=15, huber_delta=0.01, seed=0)
    args.update(kw)
    return L.solve_batched(corrs, np.tile(B, (len(corrs), 1)), **args)


def test_min_points_is_8():
    assert L.MIN_POINTS == 8                     # the documented rule, fixed here so a change is seen
    corrs = [_exact(7, seed=1), _exact(8, seed=2), _exact(9, seed=3)]
    sol = _solve(corrs)
    assert sol.status.tolist() == [L.FEW_POINTS, L.SOLVED, L.SOLVED]
    assert sol.num_points.tolist() == [7, 8, 9]
    assert np.isnan(sol.center[0]).all() and np.isnan(sol.yaw[0])          # 7: not attempted
    for i in (1, 2):                                                       # 8 and 9 exact points: the pose
        np.testing.assert_allclose(sol.center[i], [1.0, 1.2, 20.0], atol=1e-6)
        assert abs(float(geo.wrap_angle(sol.yaw[i] - 0.4))) < 1e-6
    # the rule counts the points the solver gets (after subsampling to max_points)
    assert _solve(corrs, max_points=8).status.tolist() == [L.FEW_POINTS, L.SOLVED, L.SOLVED]
    assert _solve(corrs, max_points=7).status.tolist() == [L.FEW_POINTS] * 3


def test_depth_limits_near_their_values_real_solves():
    """Exact correspondences of small / large objects whose centre lies just inside or outside a limit."""
    assert (L.MIN_DEPTH, L.MAX_DEPTH) == (0.5, 200.0)
    corrs = [_exact(60, center=(0.01, 0.01, z), scale=0.02, seed=4) for z in (0.45, 0.55)]
    corrs += [_exact(60, center=(5.0, 1.0, z), scale=10.0, seed=5) for z in (199.0, 201.0)]
    sol = _solve(corrs)
    assert sol.status.tolist() == [L.BEHIND_CAMERA, L.SOLVED, L.SOLVED, L.BEYOND_RANGE]
    np.testing.assert_allclose(sol.center[:, 2], [0.45, 0.55, 199.0, 201.0], rtol=1e-6)


def test_depth_limits_at_their_values(monkeypatch):
    """The status rule on solver outputs exactly at the limits (a stub solver returns them): t_z = 0.5 and
    t_z = 200 are solved; the next float below / above is not; a NaN anywhere is NON_FINITE."""
    tz = np.array([np.nextafter(0.5, 0.0), 0.5, 200.0, np.nextafter(200.0, np.inf), 20.0, 20.0, -3.0])
    t = np.stack([np.zeros(7), np.zeros(7), tz], -1)
    t[5, 0] = np.nan
    yaw = np.array([0.1, 0.1, 0.1, 0.1, np.nan, 0.1, 0.1])

    def stub(x, p, w, b, mask, **kw):
        n = x.shape[0]
        return PnPResult(yaw=torch.from_numpy(yaw[:n]), t=torch.from_numpy(t[:n]), cost=torch.zeros(n, dtype=x.dtype),
                         converged=torch.ones(n, dtype=torch.bool), covariance=torch.zeros(n, 4, 4, dtype=x.dtype))
    monkeypatch.setattr(L, "solve_pnp_4dof", stub)
    sol = _solve([_exact(20, seed=i) for i in range(7)])
    assert sol.status.tolist() == [L.BEHIND_CAMERA, L.SOLVED, L.SOLVED, L.BEYOND_RANGE, L.NON_FINITE, L.NON_FINITE,
                                   L.BEHIND_CAMERA]
    assert L.status_counts(sol.status) == {"solved": 2, "unsolved": 5, "no_match": 0, "few_points": 0,
                                           "non_finite": 2, "behind_camera": 2, "beyond_range": 1}


def test_non_finite_from_a_real_solve():
    """Finite inputs the solver accepts, weights of 1e300: the weighted residuals overflow, the solution is
    NaN -> NON_FINITE (and it keeps the detector's row in the PnP variant)."""
    good = _exact(50, seed=6)
    huge = L.Correspondences(good.x_obj, good.p_norm, np.full(50, 1e300), good.uv)
    sol = _solve([good, huge])
    assert sol.status.tolist() == [L.SOLVED, L.NON_FINITE]
    assert not np.isfinite(sol.center[1]).all()
    base = V.Base(center=np.array([[1.0, 1.2, 21.0], [1.0, 1.2, 21.0]]), dims=np.tile([1.5, 1.6, 3.9], (2, 1)),
                  yaw=np.array([0.3, 0.3]), score=np.array([0.9, 0.8]), depth=np.array([21.0, 21.0]),
                  b=np.tile(B, (2, 1)), in_class=np.array([True, True]))
    pnp = V.pnp_variant(base, sol, np.array([0.5, 0.5]), "")
    np.testing.assert_array_equal(pnp.center[1], base.center[1])
    assert pnp.score.tolist() == [0.5, 0.8]
    assert V.counts(pnp, base.in_class) == {"detections": 2, "pnp": 1, "detector": 1, "detector_why": {"non_finite": 1}}


def test_counts_see_only_the_evaluated_classes():
    """Six detections, two of another class (one of them with the variant's own box, one failed): the
    counts are over the four evaluated ones, each failure named by its reason."""
    in_class = np.array([True, True, False, True, False, True])
    own = np.array([True, False, True, False, False, True])
    why = np.array([L.SOLVED, L.FEW_POINTS, L.SOLVED, L.BEYOND_RANGE, L.NON_FINITE, L.SOLVED])
    v = V.Variant(center=np.zeros((6, 3)), dims=np.ones((6, 3)), yaw=np.zeros(6), score=np.ones(6), own=own, why=why)
    assert V.counts(v, in_class) == {"detections": 4, "pnp": 2, "detector": 2,
                                     "detector_why": {"few_points": 1, "beyond_range": 1}}
    # the base variant: every evaluated detection keeps the detector's box "because the variant keeps it";
    # rows of another class are OTHER_CLASS and counted nowhere
    base = V.Base(center=np.zeros((6, 3)), dims=np.ones((6, 3)), yaw=np.zeros(6), score=np.ones(6),
                  depth=np.full(6, 10.0), b=np.zeros((6, 3)), in_class=in_class)
    bv = V.base_variant(base)
    assert bv.why.tolist() == [L.SOLVED, L.SOLVED, L.OTHER_CLASS, L.SOLVED, L.OTHER_CLASS, L.SOLVED]
    assert V.counts(bv, in_class) == {"detections": 4, "pnp": 0, "detector": 4,
                                      "detector_why": {"variant_keeps_detector": 4}}
    # every reason has its name
    assert {V.REASON_NAMES[int(s)] for s in L.FAILURES} == {"no_match", "few_points", "non_finite", "behind_camera",
                                                            "beyond_range"}
    with pytest.raises(KeyError):
        V.REASON_NAMES[int(L.OTHER_CLASS)]      # never a reason: such rows are not counted


def test_counts_name_an_unknown_reason_by_its_code():
    v = V.Variant(center=np.zeros((2, 3)), dims=np.ones((2, 3)), yaw=np.zeros(2), score=np.ones(2),
                  own=np.array([False, False]), why=np.array([42, L.FEW_POINTS]))
    assert V.counts(v, np.array([True, True]))["detector_why"] == {"42": 1, "few_points": 1}
