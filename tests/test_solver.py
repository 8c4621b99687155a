"""The explicit solver on hand-worked, degenerate and classic MPC mp-QPs."""

from __future__ import annotations

import dataclasses

import daqp
import numpy as np
import pytest
import scipy.optimize

from tiltgen.explicit import checked_daqp, examples
from tiltgen.explicit.mpqp import MPQP, MPQPError
from tiltgen.explicit.partition import Partition, save_partition
from tiltgen.explicit.qp import solve_qp
from tiltgen.explicit.solver import SolverSettings, Tolerances, facets, solve, subproblems
from tiltgen.explicit.solver.ldp import to_ldp
from tiltgen.explicit.verify import verify


def _by_active(part: Partition) -> dict[tuple[int, ...], int]:
    return {part.active_set(i): i for i in range(part.n_regions)}


def _halfspaces(part: Partition, i: int) -> set[tuple[float, ...]]:
    A, b = part.region(i)
    return {tuple(np.round(np.append(a, bi), 9)) for a, bi in zip(A, b, strict=True)}


def _unit(*row: float) -> tuple[float, ...]:
    """Row (a, b) of a't <= b normalised as the partition stores it."""
    row = np.array(row, dtype=float)
    return tuple(np.round(row / np.linalg.norm(row[:-1]), 9))


def test_hand_1d_exact():
    part = solve(examples.hand_1d(), progress=False)
    assert part.n_regions == 3
    regions = _by_active(part)
    assert set(regions) == {(), (0,), (1,)}
    # theta <= -1: z = 1;  |theta| <= 1: z = -theta;  theta >= 1: z = -1
    expected = {
        (0,): ({_unit(1, -1), _unit(-1, 2)}, [[0.0]], [1.0]),
        (): ({_unit(1, 1), _unit(-1, 1)}, [[-1.0]], [0.0]),
        (1,): ({_unit(-1, -1), _unit(1, 2)}, [[0.0]], [-1.0]),
    }
    for active, (rows, K, c) in expected.items():
        i = regions[active]
        assert _halfspaces(part, i) == rows
        np.testing.assert_allclose(part.K[i], K, atol=1e-12)
        np.testing.assert_allclose(part.c[i], c, atol=1e-12)
    assert sorted(part.neighbours(regions[()])) == sorted([regions[(0,)], regions[(1,)]])


def test_hand_2d_exact():
    part = solve(examples.hand_2d(), progress=False)
    assert part.n_regions == 6
    regions = _by_active(part)
    box = {
        "x+": _unit(1, 0, 3),
        "x-": _unit(-1, 0, 3),
        "y+": _unit(0, 1, 3),
        "y-": _unit(0, -1, 3),
    }
    expected = {
        (): {_unit(1, 0, 1), _unit(0, 1, 1), _unit(1, 1, 1.5), box["x-"], box["y-"]},
        (0,): {_unit(-1, 0, -1), _unit(0, 1, 0.5), box["x+"], box["y-"]},
        (1,): {_unit(0, -1, -1), _unit(1, 0, 0.5), box["y+"], box["x-"]},
        # the strip |theta1 - theta2| <= 0.5 reaches the box corner (3, 3)
        (2,): {_unit(-1, -1, -1.5), _unit(1, -1, 0.5), _unit(-1, 1, 0.5), box["x+"], box["y+"]},
        (0, 2): {_unit(0, -1, -0.5), _unit(-1, 1, -0.5), box["x+"]},
        (1, 2): {_unit(-1, 0, -0.5), _unit(1, -1, -0.5), box["y+"]},
    }
    assert set(regions) == set(expected)
    for active, rows in expected.items():
        assert _halfspaces(part, regions[active]) == rows, active
    for theta in np.random.default_rng(1).uniform(-3, 3, size=(200, 2)):
        z = part.evaluate(theta)
        assert z is not None
        np.testing.assert_allclose(z, solve_qp(examples.hand_2d(), theta)[0], atol=1e-9)
    # adjacency is symmetric and the interior region touches all but the two vertex regions
    for i in range(part.n_regions):
        for j in part.neighbours(i):
            assert i in part.neighbours(j)
    assert len(part.neighbours(regions[()])) == 3


DEGENERATE = [
    examples.duplicated_constraints,
    examples.primal_degenerate,
    examples.lower_dimensional,
    examples.weakly_active,
    examples.dual_degenerate,
]


@pytest.mark.parametrize("make", DEGENERATE, ids=lambda f: f.__name__)
def test_degenerate_no_holes_no_overlaps(make):
    p = make()
    part = solve(p, progress=False)
    report = verify(part, p, samples=3000, seed=3)
    assert report.holes == 0
    assert report.overlaps_with_different_laws == 0
    assert report.infeasible_but_claimed == 0
    assert report.passed, report
    _assert_no_full_dimensional_overlap(part)
    assert part.meta["unresolved_witnesses"] == 0 and part.meta["unresolved_samples"] == 0


def test_duplicated_constraints_same_partition_as_hand_1d():
    part = solve(examples.duplicated_constraints(), progress=False)
    ref = solve(examples.hand_1d(), progress=False)
    assert part.n_regions == 3
    np.testing.assert_allclose(np.sort(part.c[:, 0]), np.sort(ref.c[:, 0]), atol=1e-12)


@pytest.mark.parametrize(
    ("make", "regions"),
    [
        (lambda: examples.double_integrator(5), 51),
        (lambda: examples.random_system(3, 1, 4, seed=1), 33),
        (lambda: examples.random_system(4, 2, 3, seed=2, unstable=True), 189),
    ],
    ids=["double_integrator_N5", "random_3x1", "random_4x2_unstable"],
)
def test_mpc_examples(make, regions):
    p = make()
    part = solve(p, progress=False)
    assert part.n_regions == regions
    report = verify(part, p, samples=2000)
    assert report.passed, report
    assert report.max_abs_error < 1e-8
    # every optimal active set met by sampling is a region (up to lower-dimensional ones)
    found = {part.active_set(i) for i in range(part.n_regions)}
    rng = np.random.default_rng(7)
    for theta in rng.uniform(p.theta_lb, p.theta_ub, size=(300, p.nth)):
        i = part.locate(theta)
        sol = solve_qp(p, theta)
        assert (i >= 0) == (sol is not None)
    assert len(found) == part.n_regions


def test_minimal_h_representation():
    """Every stored row is a facet: dropping it lets an LP go beyond it."""
    p = examples.random_system(3, 1, 4, seed=1)
    part = solve(p, progress=False)
    for i in range(part.n_regions):
        A, b = part.region(i)
        for k in range(A.shape[0]):
            others = np.delete(np.arange(A.shape[0]), k)
            res = scipy.optimize.linprog(
                -A[k], A_ub=A[others], b_ub=b[others] + 1e-12, bounds=(None, None)
            )
            unbounded = res.status == 3
            assert unbounded or (res.status == 0 and -res.fun > b[k] + 1e-9), (i, k)


def test_deterministic():
    p = examples.random_system(4, 2, 3, seed=2, unstable=True)
    a, b = solve(p, progress=False), solve(p, progress=False)
    for f in dataclasses.fields(Partition):
        if f.name != "meta":
            np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name))
    assert a.meta["mpqp_hash"] == b.meta["mpqp_hash"] == p.content_hash()


def test_meta_has_timings_and_settings():
    part = solve(examples.hand_1d(), progress=False)
    meta = part.meta
    assert meta["n_regions"] == 3 and meta["seconds_total"] >= 0
    assert meta["settings"]["tolerances"]["lowdim"] > 0
    assert {"seconds_exploration", "ldp_solves", "candidates_tested"} <= set(meta)


def test_infeasible_everywhere_raises_without_output(tmp_path):
    with pytest.raises(MPQPError, match="infeasible for every parameter") as info:
        part = solve(examples.infeasible_everywhere(), progress=False)
        save_partition(part, tmp_path)
    assert "\n" not in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_fixed_parameter():
    """A parameter with lb == ub is held fixed; the law still covers it."""
    p = examples.hand_2d()
    p = p.replace(theta_lb=np.array([-3.0, 0.7]), theta_ub=np.array([3.0, 0.7]))
    part = solve(p, progress=False)
    assert part.n_regions == 3  # theta2 = 0.7 crosses the interior, edge 2 and edge 0 -> no
    for t1 in np.linspace(-3, 3, 41):
        theta = np.array([t1, 0.7])
        np.testing.assert_allclose(part.evaluate(theta), solve_qp(p, theta)[0], atol=1e-9)


def test_parameter_only_constraint():
    """A constraint without z restricts the feasible parameters (theta <= 1)."""
    p = examples.hand_1d()
    p = MPQP(
        H=p.H, F=p.F, G=np.vstack([p.G, [[0.0]]]), w=np.append(p.w, 1.0),
        S=np.vstack([p.S, [[-1.0]]]), theta_lb=p.theta_lb, theta_ub=p.theta_ub,
    )  # fmt: skip
    part = solve(p, progress=False)
    assert part.n_regions == 2
    assert part.locate(np.array([1.5])) == -1
    assert verify(part, p, samples=500).passed


class _FaultyDAQP:
    """DAQP with the failures met on the tiltrotor's mp-QP, injected deterministically: every
    ``period``-th call cycles (exitflag -2) and the one half a period later reports optimality at a
    point off by 0.5 (what DAQP did on nearly empty, badly conditioned regions)."""

    def __init__(self, period: int) -> None:
        self.period = period
        self.calls = 0

    def solve(self, *args, **kwargs):
        return self.inject(*daqp.solve(*args, **kwargs))

    def Model(self) -> _FaultyModel:  # DAQP's name
        return _FaultyModel(self)

    def inject(self, x, fval, flag, info):
        """The answer of one call, faulty if its turn has come."""
        self.calls += 1
        if self.calls % self.period == 0:
            return x, fval, -2, info
        if self.calls % self.period == self.period // 2 and flag == 1:
            return np.asarray(x) + 0.5, fval, 1, info
        return x, fval, flag, info


class _FaultyModel:
    """A DAQP workspace whose answers share the faults of :class:`_FaultyDAQP`."""

    def __init__(self, faults: _FaultyDAQP) -> None:
        self.faults, self.model = faults, daqp.Model()

    @property
    def settings(self):
        return self.model.settings

    @settings.setter
    def settings(self, value) -> None:
        self.model.settings = value

    def setup(self, *args, **kwargs):
        return self.model.setup(*args, **kwargs)

    def update(self, **kwargs):
        return self.model.update(**kwargs)

    def solve(self):
        return self.faults.inject(*self.model.solve())


def _assert_well_formed(part: Partition) -> None:
    """Every region has enough rows to be bounded, its interior point strictly inside and lies
    in the box (an LP per coordinate and direction)."""
    nth = part.theta_lb.size
    for i in range(part.n_regions):
        A, b = part.region(i)
        assert A.shape[0] >= nth + 1, (i, A.shape)
        assert np.all(A @ part.interior_points[i] < b), i
        for j in range(nth):
            for sign in (1.0, -1.0):
                res = scipy.optimize.linprog(
                    -sign * np.eye(nth)[j], A_ub=A, b_ub=b, bounds=(None, None)
                )
                assert res.status == 0, (i, j, res.message)
                assert part.theta_lb[j] - 1e-9 <= res.x[j] <= part.theta_ub[j] + 1e-9


def test_near_parameter_rows():
    """Parameter-only rows and rows with a tiny z part, all rows unit norm (the tiltrotor's
    structure): regions well formed, partition verified."""
    p = examples.near_parameter_rows()
    part = solve(p, progress=False)
    _assert_well_formed(part)
    report = verify(part, p, samples=3000)
    assert report.passed and report.max_abs_error < 1e-9, report


def test_daqp_failures_fall_back(monkeypatch):
    """Regression (tiltrotor: regions without rows, overlaps everywhere): DAQP answers that are
    wrong or failed are detected and re-solved, never read as "redundant" or "infeasible"."""
    p = examples.near_parameter_rows()
    reference = solve(p, progress=False)
    monkeypatch.setattr(checked_daqp, "daqp", _FaultyDAQP(period=7))
    part = solve(p, progress=False)
    assert part.meta["ldp_fallbacks"] > 0 and part.meta["qp_fallbacks"] > 0
    _assert_well_formed(part)
    assert verify(part, p, samples=3000).passed
    assert set(_by_active(part)) == set(_by_active(reference))


def _assert_no_full_dimensional_overlap(part: Partition) -> None:
    """No two regions share an interior point (an LP with a margin per pair)."""
    for i in range(part.n_regions):
        for j in range(i + 1, part.n_regions):
            A = np.vstack([part.region(i)[0], part.region(j)[0]])
            b = np.concatenate([part.region(i)[1], part.region(j)[1]])
            # max r s.t. A theta + r <= b (rows have unit norm): the inscribed ball radius
            res = scipy.optimize.linprog(
                np.r_[np.zeros(A.shape[1]), -1.0],
                A_ub=np.hstack([A, np.ones((A.shape[0], 1))]),
                b_ub=b,
                bounds=[(None, None)] * A.shape[1] + [(None, 1.0)],
            )
            assert res.status != 0 or -res.fun < 1e-7, (i, j)


def test_projection_witnesses_agree_with_the_facet_ldp():
    """A row certified as a facet by projecting the centre is one, and its witness is the point
    the facet LDP returns (the closest point to the centre beyond the row)."""
    rng = np.random.default_rng(4)
    A = rng.standard_normal((40, 3))
    A /= np.linalg.norm(A, axis=1)[:, None]
    b = rng.uniform(0.5, 1.5, size=40)
    t = np.zeros(3)
    certified, points, _ = facets._projection_witnesses(A, b, t, 1e-9)
    assert 0 < certified.sum() < 40
    for r in np.flatnonzero(certified):
        others = np.delete(np.arange(40), r)
        x, _, flag, _ = daqp.solve(
            np.eye(3), -t, A, np.where(np.arange(40) == r, 1e30, b),
            np.where(np.arange(40) == r, b + 1e-9, -1e30), np.zeros(40, dtype=np.int32),
        )  # fmt: skip
        assert flag == 1
        np.testing.assert_allclose(points[r], x, atol=1e-9)
        assert np.all(A[others] @ points[r] <= b[others])


def test_small_active_set_witnesses_are_the_facet_ldps_answers():
    """The closed-form facet LDPs (up to four active rows): every row they certify is a facet
    and its point is the facet LDP's answer; they certify rows the projection does not (two or
    more active rows), and none of the rows the LDP finds redundant."""
    rng = np.random.default_rng(7)
    k, n, m = 20, 6, 30
    A = rng.standard_normal((k, m, n))
    A /= np.linalg.norm(A, axis=2)[:, :, None]
    b = rng.uniform(0.3, 1.2, size=(k, m))
    t = np.zeros((k, n))
    projected, _, violated = facets._projection_witnesses(A, b, t, 1e-9)
    todo = ~projected
    MM = A @ np.swapaxes(A, 1, 2)
    found = facets._small_active_set_witnesses(A, MM, b, b.copy(), t, todo, 1e-9, 1e-9)
    sizes = []
    for i, r, x in found:
        assert todo[i, r]
        beyond = np.arange(m) == r
        ldp, _, flag, _ = daqp.solve(
            np.eye(n), -t[i], A[i], np.where(beyond, 1e30, b[i]),
            np.where(beyond, b[i] + 1e-9, -1e30), np.zeros(m, dtype=np.int32),
            primal_tol=1e-11,
        )  # fmt: skip
        assert flag == 1
        np.testing.assert_allclose(x, ldp, atol=1e-9)
        sizes.append(int(violated[i, r].sum()))
    assert len(found) > 10 and max(sizes) >= 2
    for i, r in zip(*todo.nonzero(), strict=True):
        beyond = np.arange(m) == r
        flag = daqp.solve(
            np.eye(n), -t[i], A[i], np.where(beyond, 1e30, b[i]),
            np.where(beyond, b[i] + 1e-9, -1e30), np.zeros(m, dtype=np.int32),
        )[2]  # fmt: skip
        assert flag == 1 or (i, r) not in {(f[0], f[1]) for f in found}


def test_thin_set_is_shown_empty_from_a_point_of_it(monkeypatch):
    """interior_point on a slab thinner than the ball (and on one wide enough): where a point
    of the unshrunk set is known, a Farkas certificate from it decides "empty" without the
    retry from that point or the LP; the wide slab still gets its point."""
    from tiltgen.explicit.tolerances import CheckTolerances

    calls = []
    real = checked_daqp.daqp.solve

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(checked_daqp.daqp, "solve", counted)
    points = checked_daqp.ClosestPoint(3, CheckTolerances(), checked_daqp.FallbackLP((-2.0, 2.0)))
    a = np.array([1.0, 2.0, 2.0]) / 3.0
    box = np.vstack([np.eye(3), -np.eye(3)])
    A = np.vstack([a, -a, box])
    for width, empty in ((1e-8, True), (1e-6, False)):
        b = np.r_[0.3 + width, -0.3, np.ones(6)]
        calls.clear()
        x = points.interior_point(A, b, 1e-7, np.zeros(3))
        assert (x is None) == empty
        if empty:
            assert len(calls) == 2 and points.n_lp == 0
        else:
            assert (A @ x <= b - 1e-7 + 1e-9).all()


def test_daqp_false_empty_verdict_is_rechecked(monkeypatch):
    """Regression (3-mass example: thin regions lost): DAQP declared thin sets empty from far
    targets. Where the unshrunk set is not empty, the verdict is checked again from a point of it
    and then by an LP (here both DAQP answers on the shrunk set are "empty")."""
    p = examples.hand_2d()
    sub = subproblems.Subproblems(to_ldp(p), subproblems.Tolerances())
    real = daqp.solve
    calls = []

    def shrunk_says_empty(*args, **kwargs):
        calls.append(1)
        if len(calls) in (1, 3):
            x, fval, _, info = real(*args, **kwargs)
            return x, fval, -1, info
        return real(*args, **kwargs)

    monkeypatch.setattr(checked_daqp.daqp, "solve", shrunk_says_empty)
    cand = sub.evaluate_batch([()], [np.zeros(2)])[0]
    assert cand.status is subproblems.Status.REGION
    assert sub.n_fallback == 1


def test_farkas_certificate_spares_the_lp_only_where_it_would_say_empty(monkeypatch):
    """FallbackLP: a set empty by more than twice the accepted violation is shown so by a
    Farkas certificate without the LP; thin non-empty sets, and sets empty by less, still go to
    the LP; over random thin sets the verdicts are the LP's alone."""
    lp_calls = []
    real = checked_daqp.highspy.Highs

    def counted():  # one HiGHS instance per LP
        lp_calls.append(1)
        return real()

    monkeypatch.setattr(checked_daqp.highspy, "Highs", counted)
    lp = checked_daqp.FallbackLP(bounds=(-2.0, 2.0))
    rng = np.random.default_rng(5)
    a = rng.standard_normal(3)
    a /= np.linalg.norm(a)
    loose = np.hstack([rng.standard_normal((6, 3)), np.full((6, 1), 5.0)])

    def point(low: float, high: float):  # {low <= a'x <= high} and loose rows
        A = np.vstack([a, -a, loose[:, :3]])
        upper = np.concatenate([[high, -low], loose[:, 3]])
        lp_calls.clear()
        return lp.point(A, upper, np.full(8, -checked_daqp.INF), 1e-9, 1e-10), len(lp_calls)

    assert point(0.1, -0.1) == (None, 0)  # empty by 0.1: certified
    thin = ((0.0, 1e-12, False), (0.6e-9, -0.6e-9, False), (1.5e-9, -1.5e-9, True))
    for low, high, empty in thin:
        x, calls = point(low, high)
        assert calls == 1 and (x is None) == empty, (low, high)
    # Random thin sets around a point, some shifted to empty: the LP's verdicts, also where a
    # hint (that point) lets a certificate on the rows of least slack there decide.
    bound = checked_daqp._farkas_bound
    rows_certified = []

    def recorded(R, *args):
        certified = bound(R, *args)
        if certified:
            rows_certified.append(R.shape[0])
        return certified

    monkeypatch.setattr(checked_daqp, "_farkas_bound", recorded)
    A8 = np.vstack([a, -a, loose[:, :3]])
    empty8 = np.concatenate([[-0.1, -0.1], loose[:, 3]])  # {0.1 <= a'x <= -0.1}
    assert lp.point(A8, empty8, np.full(8, -checked_daqp.INF), 1e-9, None, np.zeros(3)) is None
    assert rows_certified == [8]  # in 3 dimensions all rows at once, though with a hint
    monkeypatch.setattr(checked_daqp, "_FARKAS_SUBSET_PARAMETERS", 4)
    verdicts, certified, hinted = [], 0, 0
    for _ in range(150):
        A = rng.standard_normal((12, 4))
        center = rng.uniform(-1, 1, 4)
        upper = A @ center + rng.choice([-1e-3, -1e-8, -1e-9, 0.0, 1e-6], 12)
        args = (A, upper, np.full(12, -checked_daqp.INF), 1e-9, 1e-10)
        lp_calls.clear()
        verdicts.append(lp.point(*args) is None)
        certified += verdicts[-1] and not lp_calls
        lp_calls.clear()
        assert (lp.point(*args, hint=center) is None) == verdicts[-1]
        hinted += verdicts[-1] and not lp_calls
        with monkeypatch.context() as m:
            m.setattr(checked_daqp, "_farkas_empty", lambda *a: False)
            assert (lp.point(*args) is None) == verdicts[-1]
    assert 0 < certified <= hinted <= sum(verdicts) < len(verdicts)
    assert min(rows_certified) < 12  # certificates on subsets of the rows


def test_same_rows_workspace_answers_as_one_shot_calls(monkeypatch):
    """ClosestPoint.on (one DAQP workspace, bounds changed per call, as the facet LDPs use it):
    the verdicts of one-shot calls, points within the check's tolerance, on random sets with a
    box and one row turned around at a time (feasible and empty ones), without a one-shot call
    of its own; bounds that cross get the one-shot verdict."""
    one_shots = []
    real = daqp.solve

    def counted(*args, **kwargs):
        one_shots.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(checked_daqp.daqp, "solve", counted)
    tol = checked_daqp.CheckTolerances()
    points = checked_daqp.ClosestPoint(5, tol, checked_daqp.FallbackLP(bounds=(-2.0, 2.0)))
    rng = np.random.default_rng(11)
    INF = checked_daqp.INF
    box = np.vstack([np.eye(5), -np.eye(5)])
    verdicts = []
    for _ in range(20):
        A = rng.standard_normal((14, 5))
        A /= np.linalg.norm(A, axis=1)[:, None]
        A = np.vstack([A, box, box[:1]])  # a duplicate of a box row stays a row
        upper = np.concatenate([A[:14] @ rng.uniform(-0.5, 0.5, 5) + rng.uniform(0.05, 1.0, 14),
                                rng.uniform(0.6, 1.0, 11)])  # fmt: skip
        target = rng.uniform(-0.5, 0.5, 5)
        region = points.on(target, A)
        for r in range(upper.size):
            up, low = upper.copy(), np.full(upper.size, -INF)
            up[r], low[r] = INF, upper[r] + rng.choice([1e-3, 0.5, 3.0])
            one_shots.clear()
            reused = region.closest(up, low, lower_rows=(r,))
            assert not one_shots
            one_shot = points.closest(target, A, up, low, lower_rows=(r,))
            assert (reused is None) == (one_shot is None)
            if one_shot is not None:
                assert np.abs(reused - one_shot).max() < 1e-8
            verdicts.append(one_shot is None)
    assert 0 < sum(verdicts) < len(verdicts)
    crossed = np.full(upper.size, -INF)
    crossed[0] = upper[0] + 1.0
    assert points.on(target, A).closest(upper, crossed, lower_rows=(0,)) is None


def _brute_force_adjacency(part: Partition) -> list[set[int]]:
    """Reference adjacency: for every pair of regions whose bounding boxes meet, and every row
    ``k`` of the first, the largest ball within row ``k``'s hyperplane inside both closures (an
    LP); rows of the second that are row ``k`` reversed (within 1e-6) are that hyperplane."""
    nr, nth = part.n_regions, part.theta_lb.size
    scale = np.append(
        np.ones(nth), max(1.0, float(np.abs(np.r_[part.theta_lb, part.theta_ub]).max()))
    )
    free = [(None, None)] * nth
    boxes = []
    for i in range(nr):
        A, b = part.region(i)
        ends = [
            scipy.optimize.linprog(s * e, A_ub=A, b_ub=b, bounds=free).x
            for e in np.eye(nth)
            for s in (1, -1)
        ]
        boxes.append((np.min(ends, axis=0), np.max(ends, axis=0)))
    out: list[set[int]] = [set() for _ in range(nr)]
    for i in range(nr):
        Ai, bi = part.region(i)
        for j in range(i + 1, nr):
            if np.any(boxes[i][0] > boxes[j][1] + 1e-7) or np.any(boxes[j][0] > boxes[i][1] + 1e-7):
                continue
            Aj, bj = part.region(j)
            for k in range(bi.size):
                same = np.linalg.norm((np.c_[Aj, bj] + np.r_[Ai[k], bi[k]]) / scale, axis=1) <= 1e-6
                if not same.any():
                    continue
                Aq = np.vstack([np.delete(Ai, k, axis=0), Aj[~same]])
                bq = np.r_[np.delete(bi, k), bj[~same]]
                within = np.sqrt(np.maximum(1.0 - (Aq @ Ai[k]) ** 2, 0.0))
                res = scipy.optimize.linprog(
                    np.r_[np.zeros(nth), -1.0], A_ub=np.c_[Aq, within], b_ub=bq,
                    A_eq=np.r_[Ai[k], 0.0][None], b_eq=[bi[k]], bounds=[*free, (None, 1.0)],
                )  # fmt: skip
                if res.status == 0 and -res.fun > 1e-6:
                    out[i].add(j)
                    out[j].add(i)
                    break
    return out


def _facets_with_several_neighbours(part: Partition) -> int:
    """How many facets (region, row) are shared by more than one neighbour."""
    nth = part.theta_lb.size
    scale = np.append(
        np.ones(nth), max(1.0, float(np.abs(np.r_[part.theta_lb, part.theta_ub]).max()))
    )
    count = 0
    for i in range(part.n_regions):
        for row in np.c_[part.region(i)[0], part.region(i)[1]]:
            across = 0
            for j in part.neighbours(i):
                other = np.c_[part.region(j)[0], part.region(j)[1]]
                across += bool(np.any(np.linalg.norm((other + row) / scale, axis=1) <= 1e-6))
            count += across > 1
    return count


@pytest.mark.parametrize(
    "make",
    [
        examples.hand_2d,
        examples.dual_degenerate,
        lambda: examples.double_integrator(5),
        lambda: examples.random_system(3, 1, 4, seed=1),
        lambda: examples.near_parameter_rows(seed=3),
    ],
    ids=["hand_2d", "dual_degenerate", "double_integrator_N5", "random_3x1", "near_rows"],
)
def test_adjacency_is_exact(make):
    """Adjacency = closures sharing an (nth-1)-dimensional piece of facet, against an LP per
    pair of regions and facet; symmetric and sorted."""
    part = solve(make(), progress=False)
    got = [set(part.neighbours(i)) for i in range(part.n_regions)]
    for i, s in enumerate(got):
        assert i not in s and all(i in got[j] for j in s)
        assert list(part.neighbours(i)) == sorted(s)
    assert got == _brute_force_adjacency(part)
    assert part.meta["seconds_adjacency"] >= 0.0


def test_adjacency_facet_shared_by_several_neighbours():
    """Regression: each facet witness records one region, so a facet shared by several regions
    lost all but one, and a witness landing in a region that touches only along a ridge (30 of
    368 inner facets of the double integrator with N = 10) lost the neighbour and added a wrong
    one. Here two facets are shared by two regions each."""
    part = solve(examples.random_system(3, 2, 2, seed=4, unstable=True), progress=False)
    assert _facets_with_several_neighbours(part) >= 2
    assert [set(part.neighbours(i)) for i in range(part.n_regions)] == _brute_force_adjacency(part)


def test_adjacency_can_be_left_out():
    """``SolverSettings(adjacency=False)``: same regions, no adjacency."""
    p = examples.double_integrator(3)
    full = solve(p, progress=False)
    bare = solve(p, progress=False, settings=SolverSettings(adjacency=False))
    for name in ("A", "b", "K", "c", "row_offsets", "interior_points"):
        np.testing.assert_array_equal(getattr(bare, name), getattr(full, name))
    assert bare.adjacency.size == 0 and not bare.adjacency_offsets.any()
    assert full.adjacency.size > 0 and bare.meta["settings"]["adjacency"] is False


def test_batched_subproblems_match_one_by_one():
    """Active sets tested as one stacked batch give the candidates, facets and witnesses of
    testing them one at a time (the batch only shares numpy calls)."""
    p = examples.random_system(4, 2, 3, seed=2, unstable=True)
    part = solve(p, progress=False)
    ldp = to_ldp(p)
    rows = {int(r): i for i, r in enumerate(ldp.rows)}
    actives = set()
    for i in range(part.n_regions):
        active = tuple(rows[r] for r in part.active_set(i))
        actives.add(active)
        actives.update(active[:k] + active[k + 1 :] for k in range(len(active)))
        actives.update(tuple(sorted((*active, j))) for j in range(ldp.m) if j not in active)
    actives = sorted(actives)
    hints = list(np.random.default_rng(0).uniform(-1.0, 1.0, size=(len(actives), ldp.nf)))
    batch = subproblems.Subproblems(ldp, subproblems.Tolerances())
    single = subproblems.Subproblems(ldp, subproblems.Tolerances())
    together = batch.evaluate_batch(actives, hints)
    alone = [single.evaluate_batch([a], [h])[0] for a, h in zip(actives, hints, strict=True)]
    statuses = {c.status for c in together}
    assert {subproblems.Status.REGION, subproblems.Status.LICQ_BROKEN} <= statuses
    assert subproblems.Status.EMPTY in statuses
    for c, d in zip(together, alone, strict=True):
        assert (c.active, c.status, c.weak_add, c.weak_drop) == (
            d.active, d.status, d.weak_add, d.weak_drop
        )  # fmt: skip
        if c.status is subproblems.Status.REGION:
            for name in ("A", "b", "t0", "l1"):
                np.testing.assert_allclose(getattr(c, name), getattr(d, name), atol=1e-12)
            np.testing.assert_array_equal(c.index, d.index)
    regions = [c for c in together if c.status is subproblems.Status.REGION]
    assert len(regions) > 50
    for (rows_b, on_b, t_b), c in zip(batch.facets_batch(regions), regions, strict=True):
        rows_s, on_s, t_s = single.facets_batch([c])[0]
        np.testing.assert_array_equal(rows_b, rows_s)
        np.testing.assert_allclose(t_b, t_s, atol=1e-12)
        np.testing.assert_allclose(on_b, on_s, atol=1e-9)


def test_front_facet_bound_drops_only_redundant_rows():
    """The one-facet dual bound that drops rows without an LDP drops only rows that stay below
    their bound over the region and the box (an LP), among them rows just behind a facet."""
    rng = np.random.default_rng(3)
    k, n, m = 20, 5, 24
    A = rng.standard_normal((k, m, n))
    A[:, 1] = A[:, 0] + 0.01 * rng.standard_normal((k, n))  # row 1 just behind row 0
    A /= np.linalg.norm(A, axis=2)[:, :, None]
    b = rng.uniform(0.3, 1.2, size=(k, m))
    b[:, 1] = b[:, 0] + 0.2
    box = np.vstack([np.eye(n), -np.eye(n)])
    A = np.concatenate([A, np.broadcast_to(box, (k, 2 * n, n))], axis=1)
    b = np.concatenate([b, np.ones((k, 2 * n))], axis=1)
    t = np.zeros((k, n))
    is_facet, _, violated = facets._projection_witnesses(A, b, t, 1e-9)
    open_rows = ~is_facet
    open_rows[:, -2 * n :] = False
    dropped = facets._front_facet_redundant(A, b, open_rows, is_facet, violated, 2 * n, 1e-9)
    assert not (dropped & ~open_rows).any()
    for i, r in zip(*dropped.nonzero(), strict=True):
        others = np.arange(A.shape[1]) != r
        res = scipy.optimize.linprog(-A[i, r], A_ub=A[i, others], b_ub=b[i, others],
                                     bounds=[(None, None)] * n)  # fmt: skip
        assert res.status == 0 and -res.fun < b[i, r], (i, r)
    behind = is_facet[:, 0]  # where row 0 is a certified facet, row 1 goes
    assert behind.sum() > 5 and dropped[behind, 1].all() and dropped[:, 2:].any()
    # A row behind the ridge of two facets, x_1 + x_2 <= 1.06 behind x_1 <= 0.5 and x_2 <= 0.5:
    # neither facet alone shows it, both do.
    e = np.eye(n)
    A = np.vstack([e[0], e[1], (e[0] + e[1]) / np.sqrt(2.0), box])[None]
    b = np.r_[0.5, 0.5, 0.75, np.ones(2 * n)][None]
    is_facet, _, violated = facets._projection_witnesses(A, b, np.zeros((1, n)), 1e-9)
    assert is_facet[0, :2].all() and not is_facet[0, 2]
    open_rows = np.zeros_like(is_facet)
    open_rows[0, 2] = True
    for known, expect in (((0,), False), ((1,), False), ((0, 1), True)):
        certified = np.zeros_like(is_facet)
        certified[0, list(known)] = True
        drop = facets._front_facet_redundant(A, b, open_rows, certified, violated, 2 * n, 1e-9)
        assert drop[0, 2] == expect, known


class _SaysEmpty(checked_daqp.ClosestPoint):
    """A checker whose DAQP calls a facet LDP empty while rows 0 and 1 are both in it, as DAQP
    did for slabs between nearly parallel rows of the unreduced tiltrotor."""

    def on(self, target, A):
        self._target, self._A = target, A
        return self

    def closest(self, upper, lower, *, lower_rows=None):
        if ((upper[:2] < checked_daqp.INF) | (lower[:2] > -checked_daqp.INF)).all():
            return None
        return super().closest(self._target, self._A, upper, lower, lower_rows=lower_rows)


def _twin_region(eps: float, offset: float = 0.0):
    """Rows 0 and 1 tilted by +-eps from x_1 <= 0.5 (row 1 at 0.5 + offset), then the box."""
    c, s = np.cos(eps), np.sin(eps)
    A = np.array([[c, s], [c, -s], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    b = np.array([0.5, 0.5 + offset, 1.0, 1.0, 1.0, 1.0])
    return A, b


def test_a_wrong_empty_verdict_between_twins_is_decided_by_the_lp():
    """A facet LDP that DAQP calls empty with a nearly parallel row in the set is decided by the
    LP where dropping the row wrongly would let the region reach beyond tol.lowdim; elsewhere
    (twins closer than that over the box, an equal row, no twin) the verdict stands unchecked."""
    tol = Tolerances()
    t = np.array([-0.5, 0.0])

    def ldps(A, b):
        points = _SaysEmpty(2, tol.checks, subproblems._LP)
        todo = np.zeros(b.size, dtype=bool)
        todo[:2] = True
        twinned = facets._twinned(A @ A.T, tol.twin)
        found = facets._facet_ldps(points, A, b, b.copy(), t, todo, twinned, tol)
        return found, points.n_lp

    # crossing twins (1 - cos 8e-8): each is a facet, 4e-4 of the box beyond the other
    A, b = _twin_region(2e-4)
    found, n_lp = ldps(A, b)
    assert [r for r, _ in found] == [0, 1] and n_lp == 2
    for r, x in found:
        assert A[r] @ x >= b[r] + tol.facet
        assert (np.delete(A @ x - b, r) <= 0.0).all()
    # twins within 2e-9 of each other over the box, an equal row, one 1e-8 behind, a row far
    # from parallel: row 0 is dropped unchecked (the region reaches at most 2e-9 beyond it in
    # the first three) and row 1 is found
    for eps, offset in ((1e-9, 0.0), (0.0, 0.0), (0.0, 1e-8), (0.3, 0.0)):
        found, n_lp = ldps(*_twin_region(eps, offset))
        assert [r for r, _ in found] == [1] and n_lp == 0, (eps, offset)


def test_central_point_accepts_no_point_of_an_empty_set():
    """x >= 1e-9 and x <= 0: empty, though the feasibility LP's point violates it by 1e-9 at
    most (within tol.feasible, which lp_point accepts); central_point returns None, and a
    point strictly inside a slab 4e-8 wide."""
    tol = Tolerances()
    points = checked_daqp.ClosestPoint(1, tol.checks, subproblems._LP)
    A = np.array([[1.0], [1.0]])
    upper, lower = np.array([checked_daqp.INF, 0.0]), np.array([1e-9, -checked_daqp.INF])
    assert points.lp_point(A, upper, lower, farkas=False) is not None
    assert points.central_point(A, upper, lower, np.zeros(1)) is None
    x = points.central_point(A, np.array([checked_daqp.INF, 4e-8]), lower, np.zeros(1))
    assert x is not None and 1e-9 < x[0] < 4e-8


def test_fallback_lp_answer_does_not_depend_on_the_lps_before():
    """FallbackLP: the same LP after other LPs (feasible, with a margin, empty) gives the same
    point bit for bit, with each of HiGHS's methods; a strict LP that no method solves raises."""
    rng = np.random.default_rng(3)
    A = rng.standard_normal((30, 6))
    A /= np.linalg.norm(A, axis=1)[:, None]
    upper = A @ rng.uniform(-0.5, 0.5, 6) + rng.uniform(0.0, 0.3, 30)
    lower = np.full(30, -checked_daqp.INF)
    for methods in (("choose",), ("simplex",), ("ipm",)):
        lp = checked_daqp.FallbackLP(bounds=(-2.0, 2.0), methods=methods)
        first = lp.point(A, upper, lower, 1e-9, None, farkas=False)
        assert first is not None and checked_daqp.violation(A, upper, lower, first) <= 1e-9
        others = (upper + rng.uniform(0.0, 1.0, 30), upper - 5.0)
        for other in others:
            lp.point(A, other, lower, 1e-9, None, farkas=False)
            dataclasses.replace(lp, margin=True).point(A, other, lower, 0.0, None, farkas=False)
        again = lp.point(A, upper, lower, 1e-9, None, farkas=False)
        assert again is not None and np.array_equal(first, again)
    empty_box = checked_daqp.FallbackLP(bounds=(1.0, -1.0), strict=True)
    with pytest.raises(RuntimeError, match="HiGHS failed"):
        empty_box.point(A, upper, lower, 1e-9, None, farkas=False)


def test_region_limit_stops_the_solve():
    """``max_regions`` stops the exploration with one clear error, before it is exceeded."""
    settings = SolverSettings(max_regions=20)
    with pytest.raises(MPQPError, match="more than 20 regions"):
        solve(examples.double_integrator(5), progress=False, settings=settings)
    assert solve(examples.hand_2d(), progress=False, settings=settings).n_regions == 6


def test_witnesses_recomputed_from_the_store_are_the_evaluations(monkeypatch):
    """Neither the box facets' rows nor the witnesses come back from an evaluation, and the
    exploration keeps per facet its row and the point on it: recomputed, the rows (the box's
    included) are exactly the candidate's, and each witness the one beyond its own facet's
    point."""
    from tiltgen.explicit.solver import exploration, subproblems
    from tiltgen.explicit.solver.coverage import beyond_facets, witness_points

    found, full, seen = [], [], {}
    add, facets_batch = exploration.Explorer._add_region, subproblems.Subproblems.facets_batch

    def recording(self, active, region_facets):
        found.append(region_facets)
        seen["ex"] = self
        add(self, active, region_facets)

    def candidates_rows(self, cands):
        out = facets_batch(self, cands)
        full.extend((c.A[f.rows], c.b[f.rows]) for c, f in zip(cands, out, strict=True))
        return out

    release = exploration.Explorer.release

    def keeping(self):  # what the exploration ended with, before the adjacency releases it
        seen["state"] = (self.store, self.probes + self.infeasible_probes)
        release(self)

    monkeypatch.setattr(exploration.Explorer, "_add_region", recording)
    monkeypatch.setattr(subproblems.Subproblems, "facets_batch", candidates_rows)
    monkeypatch.setattr(exploration.Explorer, "release", keeping)
    solve(examples.double_integrator(5), progress=False)
    (store, probes), step = seen["state"], seen["ex"].settings.tolerances.witness
    assert len(found) == len(full) == len(store) and probes
    assert any(region.box.size for region in store.regions)  # box rows rebuilt too
    for j, (region, evaluated, (A, b)) in enumerate(zip(store.regions, found, full, strict=True)):
        assert region.box.size == evaluated.box.size < A.shape[0]
        np.testing.assert_array_equal(region.all_facets(store.nf)[0], A)
        np.testing.assert_array_equal(region.all_facets(store.nf)[1], b)
        mine = [p for p in probes if p.source == j]
        facets = [p.facet for p in mine]
        expected = beyond_facets(evaluated.on[facets], evaluated.A[facets], step)
        np.testing.assert_array_equal(witness_points(store, mine, step), expected)
