"""6-D rotation: rows convention, Gram-Schmidt back to SO(3), numpy and torch alike."""

import math

import numpy as np
import pytest
import torch

from data.rotation import matrix_to_rotation_6d, rotation_6d_to_matrix


def _random_rotations(n, seed=0):
    """[n, 3, 3] float64 rotations: QR of Gaussian matrices, signs fixed so that det = +1."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[:, None, :]  # unique (Haar) Q
    q[np.linalg.det(q) < 0, :, 2] *= -1  # reflection -> rotation
    return q


def _axis_angle(axis, angle):
    """Rodrigues: rotation by `angle` about the unit vector along `axis`."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def _assert_rotation(m, atol=1e-5):
    m = np.asarray(m, np.float64)
    eye = np.broadcast_to(np.eye(3), m.shape)
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), eye, atol=atol)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=atol)


def test_random_rotations_helper_gives_rotations():
    _assert_rotation(_random_rotations(64), atol=1e-10)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_round_trip_numpy(dtype):
    rot = _random_rotations(200).astype(dtype)
    d6 = matrix_to_rotation_6d(rot)
    assert isinstance(d6, np.ndarray) and d6.shape == (200, 6) and d6.dtype == dtype
    back = rotation_6d_to_matrix(d6)
    assert isinstance(back, np.ndarray) and back.shape == (200, 3, 3) and back.dtype == dtype
    np.testing.assert_allclose(back, rot, atol=1e-5 if dtype == np.float32 else 1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_round_trip_torch(dtype):
    rot = torch.from_numpy(_random_rotations(200, seed=1)).to(dtype)
    d6 = matrix_to_rotation_6d(rot)
    assert isinstance(d6, torch.Tensor) and d6.shape == (200, 6) and d6.dtype == dtype
    back = rotation_6d_to_matrix(d6)
    assert isinstance(back, torch.Tensor) and back.shape == (200, 3, 3) and back.dtype == dtype
    torch.testing.assert_close(back, rot, atol=1e-5 if dtype == torch.float32 else 1e-12, rtol=0)


def test_round_trip_axis_angle():
    for axis, angle in [((1, 0, 0), 0.3), ((0, 1, 0), -2.0), ((0, 0, 1), math.pi - 1e-3), ((1, 2, -3), 1.1)]:
        rot = _axis_angle(axis, angle)
        np.testing.assert_allclose(rotation_6d_to_matrix(matrix_to_rotation_6d(rot)), rot, atol=1e-12)


def test_convention_is_first_two_rows():
    # A non-symmetric rotation, so that rows and columns differ: 90 degrees about z.
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    _assert_rotation(rot)
    np.testing.assert_array_equal(matrix_to_rotation_6d(rot), [0.0, -1.0, 0.0, 1.0, 0.0, 0.0])
    # Columns would give (0, 1, 0, -1, 0, 0): not what we store.
    assert not np.allclose(matrix_to_rotation_6d(rot), rot[:, :2].T.reshape(6))
    # And back: rows b1, b2, b1 x b2.
    np.testing.assert_allclose(rotation_6d_to_matrix(np.array([0.0, -1.0, 0.0, 1.0, 0.0, 0.0])), rot, atol=1e-12)


def test_convention_generic_rotation():
    rot = _axis_angle((0.3, -0.5, 0.8), 0.9)
    np.testing.assert_array_equal(matrix_to_rotation_6d(rot), np.concatenate([rot[0], rot[1]]))
    np.testing.assert_allclose(rotation_6d_to_matrix(np.concatenate([rot[0], rot[1]])), rot, atol=1e-12)


def test_gram_schmidt_of_noisy_input_is_rotation():
    rng = np.random.default_rng(2)
    rot = _random_rotations(100, seed=3)
    noisy = matrix_to_rotation_6d(rot) + rng.normal(scale=0.1, size=(100, 6))
    noisy *= rng.uniform(0.2, 5.0, size=(100, 1))  # arbitrary scale too
    out = rotation_6d_to_matrix(noisy)
    _assert_rotation(out, atol=1e-10)
    # Gram-Schmidt: the first row is the normalised first 3-vector, the second lies in the span of both.
    a1, a2 = noisy[:, :3], noisy[:, 3:]
    np.testing.assert_allclose(out[:, 0], a1 / np.linalg.norm(a1, axis=-1, keepdims=True), atol=1e-12)
    np.testing.assert_allclose(np.einsum("ni,ni->n", np.cross(a1, a2), out[:, 1]), 0.0, atol=1e-10)
    assert (np.einsum("ni,ni->n", a2, out[:, 1]) > 0).all()
    # Small noise: close to the clean rotation.
    np.testing.assert_allclose(out, rot, atol=0.5)


def test_arbitrary_non_orthogonal_input_is_rotation():
    rng = np.random.default_rng(4)
    d6 = rng.normal(size=(500, 6))
    _assert_rotation(rotation_6d_to_matrix(d6), atol=1e-10)
    _assert_rotation(rotation_6d_to_matrix(torch.from_numpy(d6.astype(np.float32))).numpy(), atol=1e-5)


def test_numpy_and_torch_agree():
    rng = np.random.default_rng(5)
    d6 = rng.normal(size=(4, 7, 6))
    from_numpy = rotation_6d_to_matrix(d6)
    from_torch = rotation_6d_to_matrix(torch.from_numpy(d6)).numpy()
    np.testing.assert_allclose(from_numpy, from_torch, atol=1e-14)
    rot = _random_rotations(28, seed=6).reshape(4, 7, 3, 3)
    np.testing.assert_array_equal(matrix_to_rotation_6d(rot), matrix_to_rotation_6d(torch.from_numpy(rot)).numpy())


@pytest.mark.parametrize("batch", [(), (5,), (2, 3), (2, 1, 4)])
def test_batch_shapes(batch):
    n = int(np.prod(batch)) if batch else 1
    rot = _random_rotations(n, seed=7).reshape(*batch, 3, 3)
    d6 = matrix_to_rotation_6d(rot)
    assert d6.shape == (*batch, 6)
    assert rotation_6d_to_matrix(d6).shape == (*batch, 3, 3)
    t6 = matrix_to_rotation_6d(torch.from_numpy(rot))
    assert t6.shape == (*batch, 6)
    assert rotation_6d_to_matrix(t6).shape == (*batch, 3, 3)
    np.testing.assert_allclose(rotation_6d_to_matrix(d6), rot, atol=1e-12)


def test_torch_gradient_flows():
    d6 = torch.randn(8, 6, dtype=torch.float64, requires_grad=True)
    rotation_6d_to_matrix(d6).sum().backward()
    assert d6.grad is not None and torch.isfinite(d6.grad).all()


def test_identity():
    np.testing.assert_array_equal(matrix_to_rotation_6d(np.eye(3)), [1, 0, 0, 0, 1, 0])
    np.testing.assert_allclose(rotation_6d_to_matrix(np.array([1.0, 0, 0, 0, 1, 0])), np.eye(3), atol=0)
