"""The paper's joint constraints C(Theta) = 0 in CasADi: zero on the manifold, nonzero off it, rank 69, Jacobian."""

from __future__ import annotations

import numpy as np
import pytest

import handkin
from handkin.constraints import Constraints, casadi_euler_to_matrix
from handkin.rotations import euler_to_matrix, matrix_to_euler, rotvec_to_matrix

SEED = 5
ON_MANIFOLD_TOL = 1e-9  # metres / dimensionless
MOVE = 1e-3  # metres: one segment moved by 1 mm
TURN = np.radians(1.0)  # one segment turned by 1 degree
FD_STEP = 1e-6
FD_TOL = 1e-7


@pytest.fixture(scope="module")
def hand() -> handkin.HandModel:
    return handkin.HandModel()


@pytest.fixture(scope="module")
def constraints(hand) -> Constraints:
    return Constraints(hand)


@pytest.fixture(scope="module")
def configurations(hand):
    rng = np.random.default_rng(SEED)
    return [hand.random_configuration(rng) for _ in range(50)]


def test_counts(constraints):
    assert constraints.n_equations == 69
    kinds = constraints.equation_kinds
    assert (kinds.count("position"), kinds.count("hardy-spicer"), kinds.count("revolute")) == (45, 4, 20)


def test_zero_at_maximal_coordinates_of_any_q(hand, constraints, configurations):
    worst = max(float(np.abs(constraints(hand.to_maximal(q))).max()) for q in configurations)
    assert worst < ON_MANIFOLD_TOL, f"|C(to_maximal(q))| reaches {worst:.3g}"


def test_flat_and_matrix_inputs_agree(hand, constraints, configurations):
    x = hand.to_maximal(configurations[0])
    np.testing.assert_array_equal(constraints(x), constraints(x.reshape(-1)))
    assert constraints(x).shape == (69,)
    assert constraints.jacobian(x).shape == (69, 96)


def test_nonzero_when_one_segment_moves_by_a_millimetre(hand, constraints, configurations):
    rng = np.random.default_rng(SEED)
    for q in configurations[:10]:
        x = hand.to_maximal(q)
        for s in range(16):
            direction = rng.normal(size=3)
            moved = x.copy()
            moved[s, :3] += MOVE * direction / np.linalg.norm(direction)
            # Every joint of segment s sees the whole displacement in its three position rows.
            assert np.linalg.norm(constraints(moved)) >= MOVE * (1 - 1e-6), hand.segment_names[s]


def test_nonzero_when_one_segment_turns_by_a_degree(hand, constraints, configurations):
    rng = np.random.default_rng(SEED)
    smallest = np.inf
    for q in configurations[:10]:
        x = hand.to_maximal(q)
        for s in range(16):
            axis = rng.normal(size=3)
            turn = rotvec_to_matrix(TURN * axis / np.linalg.norm(axis))
            turned = x.copy()  # turn segment s about its own centroid
            turned[s, 3:] = matrix_to_euler(euler_to_matrix(x[s, 3:]) @ turn)
            smallest = min(smallest, float(np.linalg.norm(constraints(turned))))
    # A 1 degree turn moves the joint centres, a centimetre or more from the centroid, by >= 0.1 mm.
    assert smallest > 1e-4, f"a 1 degree turn of one segment gives |C| = {smallest:.3g} only"


def test_rank_69_so_the_feasible_set_has_27_dof(hand, constraints, configurations):
    for q in configurations[:10]:
        J = constraints.jacobian(hand.to_maximal(q))
        s = np.linalg.svd(J, compute_uv=False)
        assert np.linalg.matrix_rank(J) == 69
        assert s[-1] > 1e-3 * s[0], f"nearly rank deficient: singular values {s[0]:.3g} .. {s[-1]:.3g}"
        assert 96 - np.linalg.matrix_rank(J) == hand.nv


def test_tangent_directions_of_the_hand_lie_in_the_null_space(hand, constraints, configurations):
    """d/dv C(to_maximal(q (+) v)) = 0: every one of the 27 motions of the hand keeps the constraints."""
    for q in configurations[:3]:
        J = constraints.jacobian(hand.to_maximal(q))
        for k in range(hand.nv):
            dv = np.zeros(hand.nv)
            dv[k] = FD_STEP
            dx = hand.to_maximal(hand.integrate(q, dv)) - hand.to_maximal(hand.integrate(q, -dv))
            dx[:, 3:] = (dx[:, 3:] + np.pi) % (2 * np.pi) - np.pi  # Euler angles near +-pi
            np.testing.assert_allclose(J @ dx.reshape(-1) / (2 * FD_STEP), 0.0, atol=1e-6)


def test_jacobian_matches_finite_differences(hand, constraints, configurations):
    worst = 0.0
    for q in configurations[:5]:
        x = hand.to_maximal(q).reshape(-1)
        J = constraints.jacobian(x)
        for k in range(96):
            dx = np.zeros(96)
            dx[k] = FD_STEP
            fd = (constraints(x + dx) - constraints(x - dx)) / (2 * FD_STEP)
            worst = max(worst, float(np.abs(fd - J[:, k]).max()))
    assert worst < FD_TOL, f"constraint Jacobian differs from central differences by {worst:.3g}"


def test_joint_angles_from_maximal_coordinates(hand, constraints, configurations):
    worst = 0.0
    for q in configurations:
        expected = np.array([hand.joint_angles(q)[n] for n in hand.joint_names])
        worst = max(worst, float(np.abs(constraints.joint_angles(hand.to_maximal(q)) - expected).max()))
    assert worst < ON_MANIFOLD_TOL, f"joint angles from maximal coordinates differ by {worst:.3g} rad"


def test_position_scale_multiplies_only_the_position_rows(hand, constraints, configurations):
    millimetres = Constraints(hand, position_scale=1000.0)
    x = hand.to_maximal(configurations[0])
    x[3, :3] += MOVE
    x[5, 3:] += 0.01
    kinds = np.array(constraints.equation_kinds)
    metres, mm = constraints(x), millimetres(x)
    np.testing.assert_allclose(mm[kinds == "position"], 1000.0 * metres[kinds == "position"], rtol=1e-12)
    np.testing.assert_allclose(mm[kinds != "position"], metres[kinds != "position"], rtol=1e-12, atol=0)


def test_casadi_euler_matches_numpy():
    rng = np.random.default_rng(SEED)
    for theta in rng.uniform(-np.pi, np.pi, size=(20, 3)):  # NumPy's sin and cos vary by a few ulps with the CPU
        np.testing.assert_allclose(np.array(casadi_euler_to_matrix(theta), dtype=float), euler_to_matrix(theta),
                                   atol=1e-14)
