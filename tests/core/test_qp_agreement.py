"""The filter's QP answer agrees with independent solvers, with and without culling."""

from __future__ import annotations

import numpy as np

from companion.cbf import CBFFilter, FilterStatus
from companion.maps import load_map, scatter_map
from companion.qp import Problem, solve_problem


def test_filter_matches_quadprog_on_1000_states(hallway, states) -> None:
    f = CBFFilter(hallway)
    statuses = {s: 0 for s in FilterStatus}
    active_compared = 0
    for pos, vel, u_ref in states(hallway, 1200, seed=11):
        result = f.solve(pos, vel, u_ref)
        statuses[result.status] += 1
        full, ids = f.problem(pos, vel, u_ref, cull=False)
        reference = solve_problem(full, "quadprog")
        assert reference.found
        assert result.status.safe
        np.testing.assert_allclose(result.u, reference.x, atol=1e-6, rtol=0)
        # active sets: quadprog's multipliers vs the filter's tight rows, away from degeneracy
        z = reference.z
        strict = z > 1e-5
        slack = full.G @ reference.x - full.h
        degenerate = (z <= 1e-5) & (slack <= 1e-5)
        if not degenerate.any():
            assert set(ids[strict].tolist()) == set(result.active.tolist())
            active_compared += 1
    assert statuses[FilterStatus.OPTIMAL] > 300  # the QP really was exercised
    assert statuses[FilterStatus.UNCONSTRAINED] > 100
    assert active_compared > 1000


def test_clarabel_agrees_too(hallway, states) -> None:
    f = CBFFilter(hallway)
    for pos, vel, u_ref in states(hallway, 200, seed=12):
        result = f.solve(pos, vel, u_ref)
        full, _ = f.problem(pos, vel, u_ref, cull=False)
        reference = solve_problem(full, "clarabel")
        assert reference.found
        np.testing.assert_allclose(result.u, reference.x, atol=1e-6, rtol=0)


def test_culling_never_changes_the_answer_on_a_large_map(states) -> None:
    m = scatter_map(3000, seed=5)
    f = CBFFilter(m)
    evaluated = []
    for pos, vel, u_ref in states(m, 300, seed=13, speed=3.0, accel=30.0):
        result = f.solve(pos, vel, u_ref)
        full, _ = f.problem(pos, vel, u_ref, cull=False)
        reference = solve_problem(full, "quadprog")
        assert reference.found
        np.testing.assert_allclose(result.u, reference.x, atol=1e-6, rtol=0)
        evaluated.append(len(result.barriers))
    # and the culling really culls: most of the 3004 barriers are never evaluated
    assert np.median(evaluated) < 0.15 * len(f.barriers)


def test_pillar_room_and_accel_bounds_agree_with_quadprog(states) -> None:
    from companion.params import CBFParams

    m = load_map("pillar_room")
    f = CBFFilter(m, CBFParams(accel_limit=6.0))
    for pos, vel, u_ref in states(m, 300, seed=14, speed=1.0):
        result = f.solve(pos, vel, u_ref)
        full, _ = f.problem(pos, vel, u_ref, cull=False)
        reference = solve_problem(full, "quadprog")
        if not reference.found:
            assert result.status in (FilterStatus.RELAXED, FilterStatus.FALLBACK)
            continue
        np.testing.assert_allclose(result.u, reference.x, atol=1e-6, rtol=0)
        assert np.all(np.abs(result.u) <= 6.0 + 1e-9)


def test_problem_validation_rejects_bad_shapes_and_nan() -> None:
    import pytest

    with pytest.raises(ValueError, match="P"):
        Problem(np.eye(3), np.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        Problem(np.eye(2), np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match="columns"):
        Problem(np.eye(2), np.zeros(2), np.ones((1, 3)), np.ones(1))


def test_results_stay_valid_after_later_solves(hallway) -> None:
    """piqp reuses its solution buffer; a FilterResult must not change under the caller."""
    f = CBFFilter(hallway)
    pos, vel = np.array([5.0, 0.5]), np.array([0.0, -0.5])
    first = f.solve(pos, vel, np.array([0.0, -10.0]))
    kept = first.u.copy()
    for push in (-3.0, -6.0, -9.0):
        f.solve(pos, vel, np.array([1.0, push]))
    np.testing.assert_array_equal(first.u, kept)


def test_rows_and_barriers_of_a_kept_result_do_not_change(hallway, states) -> None:
    """Every result owns its kernel record; the shared staging area never leaks into it."""
    f = CBFFilter(hallway)
    trial = states(hallway, 50, seed=21)
    kept = []
    for pos, vel, u_ref in trial:
        r = f.solve(pos, vel, u_ref)
        kept.append((r, r.rows.copy(), r.barrier_table.copy(), r.u.copy()))
    for r, rows, table, u in kept:
        np.testing.assert_array_equal(r.rows, rows)
        np.testing.assert_array_equal(r.barrier_table, table)
        np.testing.assert_array_equal(r.u, u)


def test_bound_piqp_instance_matches_the_explicit_call() -> None:
    import pytest

    from companion.qp.piqp_adapter import PiqpDense

    rng = np.random.default_rng(3)
    stage = np.zeros(2 + 3 * 3)
    bound = PiqpDense(np.eye(2), 3)
    explicit = PiqpDense(np.eye(2), 3)
    G_view, h_view = stage[2:8].reshape(2, 3).T, stage[8:11]
    bound.bind(stage[:2], G_view, h_view)
    for _ in range(200):
        G = rng.normal(size=(3, 2))
        G /= np.linalg.norm(G, axis=1, keepdims=True)
        h = rng.normal(size=3)
        q = rng.normal(size=2) * 5
        stage[:2], G_view[:, :], h_view[:] = q, G, h
        x_bound = bound.solve_bound()
        x_explicit = explicit.solve_rows(q, np.asfortranarray(G), h)
        assert (x_bound is None) == (x_explicit is None)
        if x_bound is not None:
            np.testing.assert_array_equal(x_bound, x_explicit)
    with pytest.raises(ValueError, match="shapes"):
        bound.bind(stage[:2], G_view[:2], h_view)
    with pytest.raises(ValueError, match="Fortran"):
        bound.bind(stage[:2], np.zeros((3, 2)), h_view)


def test_working_set_path_gives_the_full_qps_answer(monkeypatch, hallway, states) -> None:
    """Above _DIRECT_ROWS rows the filter solves over a working set; force that path on
    every QP state by lowering the threshold and compare with quadprog."""
    import companion.cbf as cbf

    monkeypatch.setattr(cbf, "_DIRECT_ROWS", 1)
    f = CBFFilter(hallway)
    solved = 0
    for pos, vel, u_ref in states(hallway, 400, seed=23):
        result = f.solve(pos, vel, u_ref)
        full, _ = f.problem(pos, vel, u_ref, cull=False)
        reference = solve_problem(full, "quadprog")
        assert reference.found and result.status.safe
        np.testing.assert_allclose(result.u, reference.x, atol=1e-6, rtol=0)
        solved += result.status is FilterStatus.OPTIMAL and result.row_count > 1
    assert solved > 100
